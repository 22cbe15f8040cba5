"""The benchmarks of ``hetdat bench``: one module per benchmark."""
