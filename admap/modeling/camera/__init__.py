"""admap/modeling/camera."""
