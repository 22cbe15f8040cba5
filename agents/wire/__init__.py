"""What crosses a process boundary: the versioned messages, the agent's own file and the atomic writer."""
