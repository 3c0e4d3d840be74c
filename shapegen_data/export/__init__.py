"""`shapegen export`: a dataset in another project's on-disk layout."""

from .sdfnet_original import LAYOUT as SDFNET_ORIGINAL, export_sdfnet_original

LAYOUTS = (SDFNET_ORIGINAL,)

__all__ = ["LAYOUTS", "SDFNET_ORIGINAL", "export_sdfnet_original"]
