"""HDF5 shards: writer, reader, index, verify (the only place that imports h5py)."""
