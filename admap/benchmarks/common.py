"""Pieces every benchmark harness shares: the machine's GEMM rate, latency summaries, CPU facts."""
from __future__ import annotations

import os
import platform
import statistics
import time


def gemm_gflops(n: int = 2048, reps: int = 5) -> float:
    """fp32 GEMM rate of this machine now (GFLOP/s), from an n^3 matmul."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def summarize(samples: list[float]) -> dict:
    """Mean / median / p90 / p99 (ms) and FPS of latency samples in seconds."""
    s = sorted(samples)

    def q(p: float) -> float:
        return s[min(len(s) - 1, int(round(p * (len(s) - 1))))]

    mean = statistics.fmean(s)
    return {"mean_ms": mean * 1e3, "median_ms": q(0.5) * 1e3, "p90_ms": q(0.9) * 1e3, "p99_ms": q(0.99) * 1e3,
            "fps": 1.0 / mean, "n": len(s)}


VECTOR_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16",
                "amx_tile", "amx_int8", "amx_bf16")


def vector_extensions() -> list[str]:
    """The CPU's vector extensions that matter for fp32 / int8 / bf16 inference (``/proc/cpuinfo``)."""
    from admap.deploy.runtime import cpu_flags

    flags = cpu_flags()
    return [f for f in VECTOR_FLAGS if f in flags]


def machine() -> dict:
    """CPU model, core count, vector extensions torch dispatches to, and versions."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except (AttributeError, RuntimeError):
        capability = None
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_cpu_capability": capability,
            "vector_extensions": vector_extensions(),
            "python": platform.python_version(), "torch": torch.__version__}
