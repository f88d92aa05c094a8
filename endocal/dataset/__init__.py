"""The anchored HDF5 dataset: the dataset contract (manifest, windows), session.toml parsing, shard writer/reader,
statistics, build and validation (``endo build-dataset``, ``endo dataset``)."""
