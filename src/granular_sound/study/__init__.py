"""Stage 6: the whole study: presets and configuration, the task graph (Dask), the layout of a
study folder, the paper's figures and the report of its claims."""
