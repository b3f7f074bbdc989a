"""``--shard I/N``: one deterministic slice of a dataset, for batch schedulers (Kubernetes
indexed jobs, Slurm arrays); :mod:`admap.evaluation.merge` puts the slices back together.

Slice ``I`` (0-based, as ``JOB_COMPLETION_INDEX``) of ``N`` is the contiguous block
``ids[I * n // N : (I + 1) * n // N]`` of the data's ``n`` ids in order: the slices cover every
frame once, their sizes differ by at most one, and they depend on nothing but ``n``.
"""
from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

_SPEC = re.compile(r"^\s*(\d+)\s*/\s*(\d+)\s*$")


@dataclass(frozen=True)
class Shard:
    index: int
    count: int

    def __post_init__(self):
        if not (isinstance(self.count, int) and self.count >= 1 and isinstance(self.index, int)
                and 0 <= self.index < self.count):
            raise ValueError(f"shard: expected I/N with N >= 1 and 0 <= I < N (e.g. 0/4), "
                             f"got {self.index}/{self.count}")

    @classmethod
    def parse(cls, text: str) -> Shard:
        """``"I/N"`` -> Shard; a clear error naming the expected form otherwise."""
        m = _SPEC.match(str(text))
        if m is None:
            raise ValueError(f"--shard: expected I/N (slice I of N, 0-based, e.g. 0/4), got {text!r}")
        return cls(int(m.group(1)), int(m.group(2)))

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    def bounds(self, n: int) -> tuple[int, int]:
        return self.index * n // self.count, (self.index + 1) * n // self.count

    def select(self, ids: Sequence[str]) -> list[str]:
        lo, hi = self.bounds(len(ids))
        return list(ids[lo:hi])

    def describe(self, n: int) -> dict:
        """The journal header's ``shard``: this slice and the length of the id list it was cut from."""
        return {"index": self.index, "count": self.count, "of": int(n)}
