"""admap/modeling/transformer."""
