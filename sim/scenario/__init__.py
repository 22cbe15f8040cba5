"""The scenario file: reading it, its tables (run, algorithm, agents, graph, network), warnings, memory budget."""
