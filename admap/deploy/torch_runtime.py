"""The torch backends: the exported TorchScript module, the eager deploy model, and the
official reference (the unstripped model as the official test code runs it).

Same numpy-in / numpy-out interface as :mod:`admap.deploy.runtime`, whose backends need no
torch; this module is the only deploy runtime that imports it.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from admap.deploy.cpu import num_threads
from admap.deploy.model_dir import ModelDir
from admap.deploy.strip import DeployModule, OfficialInference, set_exportable


class TorchBackend:
    """Shared numpy-in/numpy-out wrapper: subclasses set the names and implement ``_call``."""

    input_names: list[str]
    output_names: list[str]

    def _call(self, *args):
        raise NotImplementedError

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        args = [torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in self.input_names]
        with torch.inference_mode():
            out = self._call(*args)
        return {k: v.numpy() for k, v in zip(self.output_names, out)}


class TorchScriptBackend(TorchBackend):
    """The exported ``model.ts``; needs only torch (it takes the sensor inputs alone: its LSS
    computes geometry and plan inside)."""

    name = "ts"

    def __init__(self, model: ModelDir | Path, threads: int | None = None,
                 input_names: list[str] | None = None, output_names: list[str] | None = None,
                 geometry_cache: bool = True):
        """``model``: an opened model directory, or the path of a TorchScript file with its
        ``input_names`` / ``output_names``. ``geometry_cache`` is accepted like every
        runtime's; the module keeps no plan between calls."""
        torch.set_num_threads(num_threads(threads))
        if isinstance(model, ModelDir):
            path, input_names, output_names = model.file("torchscript"), model.input_names, model.output_names
        elif input_names is None or output_names is None:
            raise ValueError("a TorchScript file needs its input_names and output_names")
        else:
            path = Path(model)
        self.module = torch.jit.load(str(path), map_location="cpu").eval()
        self.input_names, self.output_names = list(input_names), list(output_names)

    def _call(self, *args):
        return self.module(*args)


class EagerBackend(TorchBackend):
    """The admap PyTorch model itself (stripped deploy model unless given otherwise)."""

    name = "torch"

    def __init__(self, model, threads: int | None = None):
        torch.set_num_threads(num_threads(threads))
        # eager PyTorch runs the eager formulation; a stripped model comes in the export one
        # (switched in place: the backend owns the model it is given)
        self.module = DeployModule(set_exportable(model, False)).eval()
        self.input_names, self.output_names = self.module.input_names, self.module.output_names

    def _call(self, *args):
        return self.module(*args)


class OfficialBackend(TorchBackend):
    """:class:`admap.deploy.strip.OfficialInference` of ``model`` (used as is: eager
    formulation expected): the reference that stripping must not change."""

    name = "official"

    def __init__(self, model):
        self.module = OfficialInference(model)
        self.input_names, self.output_names = self.module.input_names, self.module.output_names

    def _call(self, *args):
        return self.module(*args)
