"""One agent: the paper's equations (pure maths modules) and the agent process."""
