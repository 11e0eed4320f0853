"""1. Modalities: the headline fusion CNN's test MSE with its image input, its state input or both
replaced by their training mean."""

from __future__ import annotations

import numpy as np
import torch

from dmlram.analysis.explain.rounding import sig6, sig6_list
from dmlram.core.errors import ContractError

OCCLUSIONS = ("intact", "image_occluded", "state_occluded", "both_occluded")


@torch.no_grad()
def fusion_predict(fusion: torch.nn.Module, image_pred: np.ndarray, state_pred: np.ndarray) -> np.ndarray:
    """The fusion CNN's (standardised) prediction for these inputs, (N, A); 1-row inputs broadcast."""
    from dmlram.models.fusion import stack_inputs

    image_pred, state_pred = np.broadcast_arrays(np.atleast_2d(image_pred), np.atleast_2d(state_pred))
    fusion.eval()
    return fusion(torch.from_numpy(stack_inputs(image_pred, state_pred))).numpy()


def occlusion_means(image_pred: np.ndarray, state_pred: np.ndarray, train: np.ndarray) -> dict[str, np.ndarray]:
    """Each fusion channel's occlusion value: its mean over the train rows (out-of-fold predictions)."""
    if not train.any():
        raise ContractError("no train rows: cannot compute the occlusion means")
    return {"image": image_pred[train].mean(0).astype(np.float32), "state": state_pred[train].mean(0).astype(np.float32)}


def occluded_predictions(fusion, image_pred: np.ndarray, state_pred: np.ndarray, means: dict) -> dict[str, np.ndarray]:
    """The fusion's predictions with neither, one or both inputs replaced by its mean (keys: OCCLUSIONS)."""
    img_mean = np.broadcast_to(means["image"], image_pred.shape)
    st_mean = np.broadcast_to(means["state"], state_pred.shape)
    return {
        "intact": fusion_predict(fusion, image_pred, state_pred),
        "image_occluded": fusion_predict(fusion, img_mean, state_pred),
        "state_occluded": fusion_predict(fusion, image_pred, st_mean),
        "both_occluded": fusion_predict(fusion, img_mean, st_mean),
    }


def modality_occlusion(fusion, means: dict[str, np.ndarray], image_pred: np.ndarray, state_pred: np.ndarray,
                       target: np.ndarray, action_names: list[str]) -> dict:
    """Test MSE per action dimension (and their mean) intact and with each input occluded.

    `means`: occlusion_means (of the train rows); `image_pred`, `state_pred`, `target`: (N, A)
    over the test rows."""
    preds = occluded_predictions(fusion, image_pred, state_pred, means)
    mse = {}
    for name, p in preds.items():
        per_dim = ((p - target) ** 2).mean(0)
        mse[name] = {"mean": sig6(per_dim.mean()), "per_dimension": dict(zip(action_names, sig6_list(per_dim)))}
    return {
        "occlusion": "input replaced by its mean over the train rows' out-of-fold predictions",
        "train_means": {k: dict(zip(action_names, sig6_list(v))) for k, v in means.items()},
        "mse": mse,
        "mse_increase": {k: sig6(mse[k]["mean"] - mse["intact"]["mean"]) for k in OCCLUSIONS[1:]},
    }
