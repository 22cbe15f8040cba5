"""What a run writes: the summary, trajectory files, metrics, impairment counts and output folders."""
