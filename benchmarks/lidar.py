"""Lidar branch benchmark (voxelization and sparse encoder, PyTorch vs ONNX Runtime vs
spconv); the harness is ``admap.benchmarks.lidar``.

    python benchmarks/lidar.py [--threads 2] [--repeat 7] [--clouds street,cluttered] [--json OUT] [--no-onnx]
"""
from admap.benchmarks.lidar import main

raise SystemExit(main())
