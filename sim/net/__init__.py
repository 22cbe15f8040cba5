"""One networked run: the router, one OS process per agent, the recorder, their supervision and teardown."""
