"""HDF5 shards: writer, reader, index, verify (the only place that imports h5py)."""

from .reader import Dataset, is_dataset, open_dataset, read_index, require_dataset

__all__ = ["Dataset", "open_dataset", "read_index", "is_dataset", "require_dataset"]
