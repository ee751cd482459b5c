"""The trained networks and the one checkpoint format."""
