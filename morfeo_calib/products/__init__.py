"""Versioned HDF5 product store: write, read, verify, catalog."""
