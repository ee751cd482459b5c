"""Worlds: generated homes, named worlds and splits, ROS maps, reachability, pictures."""
