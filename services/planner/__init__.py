"""LensDFF planner service."""
