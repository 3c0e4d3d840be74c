"""`shapegen report`: a static HTML site of a dataset (opens from disk, works offline)."""

from .site import ReportOptions, write_report

__all__ = ["ReportOptions", "write_report"]
