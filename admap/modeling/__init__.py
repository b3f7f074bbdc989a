"""admap/modeling."""
