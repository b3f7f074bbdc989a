"""``torch.onnx.export(dynamo=True)`` with onnxscript's graph optimisation minus one rule.

The exporter's default optimisation (``optimize=True``) runs onnxscript's rewrite rules;
one of them, ``SlicesSplit`` (the two halves of a last axis taken by two Slices -> one
Split), matches a two-node pattern by visiting every pair of Slice nodes. These graphs hold
thousands of Slices, so that one rule is most of an export's time, and it has nothing to
rewrite in them (the graphs written with and without it are the same bytes; elsewhere it
would only save one node). :func:`optimize_graph` runs the default passes in their order
without it.
Every ONNX export in the package and its tests goes through :func:`export_onnx_graph`.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import torch

SKIPPED_RULES = frozenset({"SlicesSplit"})


def rewrite_rules() -> tuple:
    from onnxscript import rewriter

    rules = tuple(r for r in rewriter._DEFAULT_REWRITE_RULES if r.name not in SKIPPED_RULES)
    assert len(rules) == len(rewriter._DEFAULT_REWRITE_RULES) - len(SKIPPED_RULES), \
        "onnxscript's default rules changed: review SKIPPED_RULES"
    return rules


def optimize_graph(model) -> None:
    """In place on an ``onnx_ir.Model``: onnxscript's ``optimize_ir`` pass sequence followed by
    its ONNX fusions, as ``torch.onnx.export(optimize=True)`` runs them, with
    :func:`rewrite_rules`."""
    import onnx_ir as ir
    import onnx_ir.passes.common as common
    from onnxscript import rewriter
    from onnxscript.optimizer import _constant_folding
    from onnxscript.rewriter import onnx_fusions

    iterate = ir.passes.PassManager(
        [_constant_folding.FoldConstantsPass(
            shape_inference=True, input_size_limit=_constant_folding.DEFAULT_CONSTANT_FOLD_INPUT_SIZE_LIMIT,
            output_size_limit=_constant_folding.DEFAULT_CONSTANT_FOLD_OUTPUT_SIZE_LIMIT),
         rewriter.RewritePass(rewrite_rules()),
         common.RemoveUnusedNodesPass(), common.RemoveUnusedFunctionsPass(), common.RemoveUnusedOpsetsPass()],
        steps=2, early_stop=True)
    ir.passes.Sequential(
        common.InlinePass(), iterate, common.RemoveUnusedNodesPass(),
        common.LiftConstantsToInitializersPass(lift_all_constants=True, size_limit=0),
        common.LiftSubgraphInitializersToMainGraphPass(), common.DeduplicateInitializersPass(),
        common.CommonSubexpressionEliminationPass(), common.OutputFixPass(), common.NameFixPass())(model)
    onnx_fusions.fuse(model)


def export_onnx_graph(module: torch.nn.Module, args: tuple, path: str | Path, *, opset: int = 18,
                      input_names=None, output_names=None, dynamic_shapes=None,
                      optimize: bool = True, external_data: bool = False,
                      metadata: dict[str, str] | None = None):
    """Dynamo export of ``module(*args)`` to ``path``; returns the ``ONNXProgram``. With
    ``external_data`` the weights go to ``<path>.data`` beside it: ONNX Runtime then reads them
    straight into its initializers instead of holding a second copy inside the parsed graph.
    ``metadata``: entries of the model's ``metadata_props``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(module, args, None, dynamo=True, opset_version=opset,
                                    input_names=input_names, output_names=output_names,
                                    dynamic_shapes=dynamic_shapes, optimize=False, verbose=False)
        if optimize:
            optimize_graph(program.model)
        program.model.metadata_props.update(metadata or {})
        program.save(str(path), external_data=external_data)
    return program
