"""The `export` stage's job: the headline pair's fitted models in one self-describing folder
(`models/<D>/headline/`), which `dmlram.predictor.HeadlinePredictor` loads.

Plain file copies plus a manifest: no torch import, so the stage costs what copying costs.
"""

from __future__ import annotations

import json
import shutil

from . import layout
from .atomic import atomic_path
from .contract import file_metadata
from .crossfit import META_KEY as PREDS_META_KEY
from .errors import ContractError

MANIFEST = "headline.json"
FILES = {"image_head": "image_head.pt", "state_model": "state_model.pkl", "fusion": "fusion.pt", "norm": "norm.json"}


def export_headline(folder, *, dataset: str, backbone: str, regressor: str, norm: dict) -> dict:
    """Copy the refits (on all train episodes) of the pair's three models and the normalisation."""
    sources = {"image_head": layout.model_path(dataset, layout.image_model(backbone)),
               "state_model": layout.model_path(dataset, layout.state_model(regressor)),
               "fusion": layout.model_path(dataset, layout.fusion_model(backbone, regressor))}
    image_preds = layout.preds_path(dataset, layout.image_model(backbone))
    for path in (*sources.values(), image_preds):
        if not path.is_file():
            raise ContractError(f"{path}: not found; run `dvc repro` (a train stage writes it)")
    image_info = file_metadata(image_preds, PREDS_META_KEY)  # the features the head was trained on
    manifest = {
        "dataset": dataset, "backbone": backbone, "regressor": regressor,
        "features": image_info["features"], "frames": norm["frames"],
        "state_history": norm["state_history"], "action_names": norm["action_names"],
        "files": FILES,
    }
    with atomic_path(folder, is_dir=True) as tmp:
        for key, path in sources.items():
            shutil.copy(path, tmp / FILES[key])
        (tmp / FILES["norm"]).write_text(json.dumps(norm, indent=2) + "\n")
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
