"""Wiring: stages build graphs of task nodes; the runner keys, caches and schedules them on dask."""
