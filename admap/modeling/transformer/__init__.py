"""Transformer half: MPN neck, decoders (ADMap IIA and MapTRv2 decoupled layers), head, coder."""
