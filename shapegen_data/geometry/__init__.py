"""Normalize, watertight, SDF samples, surface and IoU points (numpy only)."""
