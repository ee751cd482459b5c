"""The bridge node: the simulated robot on zenoh, its episodes and loops."""
