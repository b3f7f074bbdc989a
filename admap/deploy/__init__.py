"""Deployment: stripping, input/output specs, frame and output crossings, export, Triton, runtimes."""
