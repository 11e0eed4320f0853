"""The policy folder (`models/<D>/headline/`): which files it holds, its manifest and format
version. Plain files and JSON, no model code, so the export stage (file copies) needs neither
torch nor the models."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from dmlram.core import layout
from dmlram.core.atomic import atomic_path
from dmlram.core.errors import ContractError

MANIFEST = layout.POLICY_MANIFEST
# 2: safetensors networks and a skops state model (1, before: torch .pt files and a pickled model)
FORMAT_VERSION = 2
FILES = layout.POLICY_FILES
MODEL_KEYS = ("image_head", "state_model", "fusion")


def write_folder(folder, write_model, norm: dict, manifest: dict) -> dict:
    """The folder, atomically: write_model(key, path) for each model, then norm and manifest."""
    manifest = {**manifest, "format_version": FORMAT_VERSION, "files": FILES}
    with atomic_path(folder, is_dir=True) as tmp:
        for key in MODEL_KEYS:
            write_model(key, tmp / FILES[key])
        (tmp / FILES["norm"]).write_text(json.dumps(norm, indent=2) + "\n")
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def export_files(folder, *, model_files: dict, norm: dict, manifest: dict) -> dict:
    """Write a policy folder from the fitted models' files (`model_files`: image_head,
    state_model, fusion -> path, already in the folder's formats; copied as they are, so this
    needs no torch), the normalisation and the manifest (what `from_pretrained` needs to
    rebuild the embedder and the histories)."""
    missing = [k for k in MODEL_KEYS if k not in model_files]
    if missing:
        raise ValueError(f"export_files: model_files lacks {missing}")
    return write_folder(folder, lambda key, path: shutil.copy(model_files[key], path), norm, manifest)


def read_manifest(folder) -> dict:
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise ContractError(f"{folder}: no {MANIFEST}; run `dvc repro` (the export stage writes it)")
    manifest = json.loads(path.read_text())
    version = manifest.get("format_version", 1)
    if version != FORMAT_VERSION:
        raise ContractError(f"{folder}: a policy folder of format {version}, this version reads {FORMAT_VERSION}; "
                            f"re-export it: `dvc repro export` (or save_pretrained from the version that wrote it)")
    return manifest
