"""The Zenoh router process and its configuration."""
