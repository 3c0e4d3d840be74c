"""HDF5 shards: writer, reader, index, verify (the only place that imports h5py)."""

from .reader import Dataset, open_dataset, read_index

__all__ = ["Dataset", "open_dataset", "read_index"]
