"""LensDFF distill service."""
