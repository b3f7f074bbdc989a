"""admap/training."""
