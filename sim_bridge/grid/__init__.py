"""Grid backends: lidar, camera, collision and actuation for many robots on a rasterised plan."""
