"""Metrics (CD, NC, F-score, IoU) and the sampling-floor analysis (numpy only)."""
