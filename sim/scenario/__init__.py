"""The scenario file: its fields, network tables, graphs, and the memory budget of a run."""
