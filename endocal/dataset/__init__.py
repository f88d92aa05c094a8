"""The anchored HDF5 dataset: session manifest, shard writer/reader, statistics, validation (``endo build-dataset``)."""
