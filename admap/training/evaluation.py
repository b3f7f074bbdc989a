"""Evaluation during and after training: deploy-path predictions of prepared frames scored by
chamfer AP / ACD / jitter (:mod:`admap.eval`), and the headline numbers of a report."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from admap.data.frame import MapElement
from admap.deploy.elements import elements_for
from admap.training.samples import Sample


@torch.no_grad()
def predict_elements(model, inputs: dict[str, Tensor], score_threshold: float = 0.0) -> list[MapElement]:
    """Deploy-path predictions of one frame as scored :class:`MapElement` s (metres)."""
    was_training = model.training
    model.eval()
    try:
        dec = model.forward_deploy(**inputs)
    finally:
        model.train(was_training)
    return elements_for(model.cfg, dec, score_threshold)


def evaluate_model(model, samples: Sequence[Sample]) -> dict:
    """Chamfer AP / ACD / jitter report (:func:`admap.eval.evaluate`) on prepared frames."""
    from admap.eval import evaluate

    preds = {s.frame_id: predict_elements(model, s.inputs) for s in samples}
    return evaluate(preds, {s.frame_id: s.gt for s in samples}, classes=model.cfg.class_names)


def summary(report: dict) -> dict:
    """The headline numbers of an evaluation report."""
    jit = [j for j in report["jitter"].values() if j["pairs"]]
    pairs = sum(j["pairs"] for j in jit)
    turn = sum(j["turning_deg"] * j["pairs"] for j in jit) / pairs if pairs else None
    energy = sum(j["energy"] * j["pairs"] for j in jit) / pairs if pairs else None
    return {"mAP": report["mAP"], "mAP_classes_with_gt": report["mAP_classes_with_gt"],
            "AP_class": report["AP_class"],
            "AP_thr": {t: float(np.mean([report["AP"][c][t] for c in report["AP"]])) for t in
                       next(iter(report["AP"].values()))},
            "ACD": report["ACD"], "jitter_turning_deg": turn, "jitter_energy": energy, "jitter_pairs": pairs}
