"""The agent process: the node, its executor, its two time modes, receivers, liveliness, trajectory and endings."""
