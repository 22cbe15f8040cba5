"""Studies: sweep grids, plans, the results store, executors, ``hetdat sweep`` and ``hetdat report``."""
