"""LensDFF evaluator service."""
