"""Whole runs: scenario files, the in-process engine, launching, metrics, recording, the CLI."""
