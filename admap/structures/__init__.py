"""Shared types below the model: the deploy input / output specs and their validation."""
