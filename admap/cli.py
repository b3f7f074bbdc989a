"""``admap``: one command for the package's jobs, each subcommand the command line it names.

    admap SUBCOMMAND [ARGS]      (admap SUBCOMMAND --help: its options and an example)

Each subcommand delegates to the ``main`` of an existing module (``python -m ...`` and the
scripts keep working). This module imports nothing heavy: torch (or the service) is loaded
by the subcommand that needs it. It sits at the top of the layers (it may import ``serve``).
"""
from __future__ import annotations

import importlib
import inspect
import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class Subcommand:
    module: str    # holds main(argv) doing the job
    summary: str
    example: str


SUBCOMMANDS: dict[str, Subcommand] = {
    "export": Subcommand("admap.deploy.export_cli", "checkpoint -> model directory: ONNX, TorchScript, manifest "
                         "(python export/to_onnx.py)",
                         "admap export --init random --seed 0 --config tiny_fusion --out models/tiny_fusion"),
    "serve": Subcommand("serve.__main__", "HTTP service over an exported model directory (python -m serve)",
                        "admap serve --model models/tiny_fusion --port 8000"),
    "evaluate": Subcommand("admap.evaluate", "an exported model over a dataset, resumable "
                           "(python -m admap.evaluate)",
                           "admap evaluate --model models/tiny_fusion --synthetic --count 8 --results out.json"),
    "score": Subcommand("admap.eval.__main__", "chamfer AP / ACD / jitter of predictions vs GT "
                        "(python -m admap.eval)", "admap score pred.json frames/ground_truth.json"),
    "bench": Subcommand("admap.benchmarks.fps", "FPS harness (python benchmarks/fps.py); "
                        "'admap bench lidar': the lidar branch benchmark",
                        "admap bench --quick --backends torch,ort"),
    "train": Subcommand("admap.training.cli", "train on synthetic frames / evaluate a checkpoint "
                        "(python -m admap.training)", "admap train --config demo_fusion --steps 100 --out demo.pth"),
    "synth": Subcommand("admap.data.synthetic.cli", "write synthetic frames and their GT "
                        "(python -m admap.data.synthetic)", "admap synth --out frames --seed 0 --count 4"),
    "viz": Subcommand("admap.viz", "picture of a frame and its predictions (python -m admap.viz)",
                      "admap viz frames/synth_0_0000 --pred pred.json --out frame.png"),
    "golden": Subcommand("admap.golden.__main__", "check against the official code's golden "
                         "fixtures (python -m admap.golden)", "admap golden tests/fixtures/golden"),
}
BENCH_LIDAR = Subcommand("admap.benchmarks.lidar", "lidar branch benchmark: voxelization and sparse encoder, "
                         "PyTorch vs ONNX Runtime vs spconv (python benchmarks/lidar.py)",
                         "admap bench lidar --threads 2 --clouds street --no-onnx")


def usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = ["usage: admap SUBCOMMAND [ARGS]   (admap SUBCOMMAND --help for its options)", "", "subcommands:"]
    for name, sub in SUBCOMMANDS.items():
        lines.append(f"  {name:<{width}}  {sub.summary}")
    lines += ["", "examples:"] + [f"  {sub.example}" for sub in SUBCOMMANDS.values()]
    return "\n".join(lines)


def run(name: str, sub: Subcommand, args: list[str]) -> int:
    """``sub``'s main on ``args``; its ``--help`` is preceded by what the subcommand does and an example."""
    if "-h" in args or "--help" in args:
        print(f"admap {name}: {sub.summary}\n\nexample:\n  {sub.example}\n", flush=True)
    main = importlib.import_module(sub.module).main
    kwargs = {"prog": f"admap {name}"} if "prog" in inspect.signature(main).parameters else {}
    try:
        return int(main(args, **kwargs) or 0)
    except SystemExit as exc:  # argparse exits (help, usage errors) end the subcommand the same way
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] == "--version":
        from admap import __version__

        print(f"admap {__version__}")
        return 0
    name, args = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"admap: unknown subcommand {name!r}; expected one of {', '.join(SUBCOMMANDS)}\n\n{usage()}",
              file=sys.stderr)
        return 2
    if name == "bench" and args[:1] == ["lidar"]:
        return run("bench lidar", BENCH_LIDAR, args[1:])
    return run(name, SUBCOMMANDS[name], args)


if __name__ == "__main__":
    raise SystemExit(main())
