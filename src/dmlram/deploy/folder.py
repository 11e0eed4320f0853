"""The policy folder (`models/<D>/headline/`): which files it holds, its manifest and format
version. Plain files and JSON, no model code, so the export stage (file copies) needs neither
torch nor the models."""

from __future__ import annotations

import json
import shutil
from importlib import metadata
from pathlib import Path

from dmlram.core import layout
from dmlram.core.atomic import atomic_path
from dmlram.core.errors import ContractError
from dmlram.core.readers import file_sha256

MANIFEST = layout.POLICY_MANIFEST
# 2: safetensors networks and a skops state model (1, before: torch .pt files and a pickled model)
FORMAT_VERSION = 2
FILES = layout.POLICY_FILES
MODEL_KEYS = ("image_head", "state_model", "fusion")


VERSIONED = ("torch", "safetensors", "scikit-learn", "skops")  # the libraries the folder's files need


sha256 = file_sha256  # what the manifest records of each file


def write_folder(folder, write_model, norm: dict, manifest: dict) -> dict:
    """The folder, atomically: write_model(key, path) for each model, each checked to open, then
    norm and the manifest, which records every file's sha256 (from_pretrained checks them) and
    the versions of the libraries that read them."""
    manifest = {**manifest, "format_version": FORMAT_VERSION, "files": FILES,
                "versions": {lib: metadata.version(lib) for lib in VERSIONED}}
    with atomic_path(folder, is_dir=True) as tmp:
        for key in MODEL_KEYS:
            write_model(key, tmp / FILES[key])
            check_model_file(key, tmp / FILES[key])
        (tmp / FILES["norm"]).write_text(json.dumps(norm, indent=2) + "\n")
        manifest["sha256"] = {FILES[k]: sha256(tmp / FILES[k]) for k in (*MODEL_KEYS, "norm")}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def check_model_file(key: str, path: Path) -> None:
    """Open a model file as what it claims to be, without torch or scikit-learn: a safetensors
    header whose tensors fill the file exactly, or a skops zip whose every entry's CRC holds.
    A damaged file stops the export here instead of travelling in the folder."""
    import zipfile

    problem = None
    try:
        if path.suffix == ".safetensors":
            with open(path, "rb") as f:
                size = int.from_bytes(f.read(8), "little")
                if not 0 < size <= path.stat().st_size - 8:  # garbage can claim a header of any size
                    raise ValueError(f"a header of {size} bytes in a file of {path.stat().st_size}")
                header = json.loads(f.read(size))
            end = max((t["data_offsets"][1] for k, t in header.items() if k != "__metadata__"), default=0)
            if path.stat().st_size != 8 + size + end:
                problem = f"{path.stat().st_size} bytes where its header says {8 + size + end}"
        else:
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
            problem = f"entry {bad} is damaged" if bad else None
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        problem = f"{type(exc).__name__}: {exc}"
    if problem:
        raise ContractError(f"{path}: the {key} file cannot be read ({problem}); re-run the stage that "
                            f"wrote it: `dvc repro --force` of its train stage (dvc.yaml)")


def check_hashes(folder, manifest: dict, keys) -> None:
    """Each of `keys`' files has the sha256 the manifest recorded (a folder of before the hashes: nothing to check)."""
    recorded = manifest.get("sha256", {})
    for key in keys:
        name = FILES[key]
        if name in recorded and sha256(Path(folder) / name) != recorded[name]:
            raise ContractError(f"{Path(folder) / name}: its sha256 is not the one {MANIFEST} recorded (the file "
                                "was changed or damaged after export); re-export: `dvc repro --force export`")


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
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ContractError(f"{path}: cannot be read ({type(exc).__name__}); re-export: `dvc repro --force export`") from None
    version = manifest.get("format_version", 1)
    if version != FORMAT_VERSION:
        raise ContractError(f"{folder}: a policy folder of format {version}, this version reads {FORMAT_VERSION}; "
                            f"re-export it: `dvc repro export` (or save_pretrained from the version that wrote it)")
    return manifest
