"""On-disk formats: pool HDF5 (Minari's layout), Parquet tables, MCAP logs."""
