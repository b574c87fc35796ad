"""A recorded run out to the tools users already open: MCAP (Foxglove), Rerun, PLY/GLB/CSV/Parquet."""
