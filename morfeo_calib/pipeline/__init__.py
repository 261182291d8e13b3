"""Stage registry, content-hash keys, incremental builds and dask execution."""
