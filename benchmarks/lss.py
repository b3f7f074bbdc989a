"""LSS view-transform benchmark (geometry + cell pooling, old scatter vs blocked segmented sum,
on eager PyTorch, ONNX Runtime and OpenVINO); the harness is ``admap.benchmarks.lss``.

    python benchmarks/lss.py [--config nuscenes_fusion] [--threads 2] [--repeat 7] [--json OUT] [--no-openvino]
"""
from admap.benchmarks.lss import main

raise SystemExit(main())
