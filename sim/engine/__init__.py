"""The in-process engine: the vectorised simulator and the link feed it draws impairments from."""
