"""LensDFF perception service."""
