"""Training: targets, matching, losses and the synthetic-data training loop."""
