"""Batch-size-1 FPS harness (``admap.benchmarks.fps``): backends side by side in one run."""
from admap.benchmarks.fps import main

if __name__ == "__main__":
    raise SystemExit(main())
