"""admap/modeling/lidar."""
