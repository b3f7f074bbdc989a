"""admap/deploy."""
