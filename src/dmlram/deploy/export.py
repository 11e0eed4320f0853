"""The `export` stage's job: the headline pair's fitted models in one self-describing folder
(`models/<D>/headline/`, `dmlram.deploy.folder.export_files`), which
`dmlram.deploy.policy.HeadlinePolicy.from_pretrained` loads.

Plain file copies plus a manifest: no torch import, so the stage costs what copying costs.
"""

from __future__ import annotations

from dmlram.core import layout
from dmlram.core.errors import ContractError
from dmlram.data.contract import file_metadata
from dmlram.data.preds import META_KEY as PREDS_META_KEY
from dmlram.deploy.folder import export_files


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
    }
    return export_files(folder, model_files=sources, norm=norm, manifest=manifest)
