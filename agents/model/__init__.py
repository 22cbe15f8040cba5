"""The model of one agent: the paper's laws, plants, controllers, references, the spec and its step; no I/O."""
