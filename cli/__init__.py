"""The ``endo`` command-line tool: thin wiring over endocal and endotrain."""
