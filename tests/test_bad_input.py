"""Every stage, given bad input, exits non-zero with one line naming the file or key and what
to do, prints no traceback, and leaves none of its outputs behind."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from conftest import BRIDGE_SLICE, ROOT, tiny_params

PY = sys.executable


def stage(project: Path, script: str, *args):
    env = {**os.environ, "DMLRAM_DEBUG": "0"}
    # as dvc.yaml runs a stage: `python stages/X.py ARGS`
    return subprocess.run([PY, str(ROOT / "stages" / f"{script}.py"), *args], cwd=project, env=env,
                          capture_output=True, text=True)


@pytest.fixture
def project(tmp_path, tiny_steps):
    """A working directory with valid params and a valid fetched + windowed tiny dataset."""
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(tiny_params()))
    raw = tmp_path / "data" / "raw" / "tiny"
    shutil.copytree(tiny_steps[0], raw)
    return tmp_path


def write_params(project, **overrides):
    p = tiny_params(**overrides)
    (project / "params.yaml").write_text(yaml.safe_dump(p))


def rewrite_steps(project, change):
    path = project / "data/raw/tiny/part-00000.parquet"
    pf = pq.ParquetFile(path)
    table = change(pq.read_table(path))
    meta = {k: v for k, v in pf.metadata.metadata.items() if k != b"ARROW:schema"}
    pq.write_table(table.replace_schema_metadata(meta), path)


def set_vectors(table, name, fn):
    col = table[name].combine_chunks()
    values = fn(col.values.to_numpy().reshape(len(col), -1).copy())
    arr = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1).astype(np.float32)), values.shape[1])
    return table.set_column(table.schema.get_field_index(name), name, arr)


def windowed(project):
    done = stage(project, "window", "tiny")
    assert done.returncode == 0, done.stderr[-2000:]
    assert (project / "data/windows/tiny/norm.json").is_file() and not (project / "data/features").exists()


def nan_state(t):
    return set_vectors(t, "state", lambda v: np.where(np.arange(len(v))[:, None] == 3, np.nan, v))


def bad_image(t):
    images = t["image"].to_pylist()
    images[5] = b"garbage"
    return t.set_column(t.schema.get_field_index("image"), "image", pa.array(images, pa.binary()))


def wrong_arch(project):
    path = project / "vit.pth"
    torch.save({"conv.weight": torch.zeros(3)}, path)
    write_params(project, **{"image.weights": str(path)})


def truncated_shard(project):
    copy = project / "bridge"
    shutil.copytree(BRIDGE_SLICE, copy)
    shard = copy / "bridge_dataset-train.tfrecord-00000-of-00001"
    shard.write_bytes(shard.read_bytes()[:200_000])
    rlds(project, path=str(copy))


def rlds(project, **cfg):
    p = tiny_params()
    p["datasets"] = ["real"]
    p["data"]["real"] = {"source": "rlds", "path": str(BRIDGE_SLICE), "layout": "auto", "splits": ["train"],
                         "max_episodes": 25, "camera": None, "image_size": None, "resize": "pad", **cfg}
    (project / "params.yaml").write_text(yaml.safe_dump(p))


def damaged(project, pattern: str, *, featurize: bool = False):
    """The windows made (and the resnet features, with `featurize`), then the files matching
    `pattern` overwritten with garbage, as a failing disk or a stray copy would leave them."""
    windowed(project)
    if featurize:
        done = stage(project, "featurize", "tiny", "resnet")
        assert done.returncode == 0, done.stderr[-2000:]
    hits = sorted(project.glob(pattern))
    assert hits, pattern
    for path in hits:
        path.write_bytes(b"\xff\xfe not what this project wrote")


# (name, how to break the project, stage and args, the message must contain, outputs that must not exist)
CASES = [
    ("unknown key", lambda p: write_params(p, **{"window.histroy": 2}), ("window", "tiny"), "window.histroy: unknown key", "data/windows/tiny"),
    ("wrong type", lambda p: write_params(p, **{"window.folds": "three"}), ("window", "tiny"), "window.folds", "data/windows/tiny"),
    ("negative count", lambda p: write_params(p, **{"data.tiny.episodes": -3}), ("fetch", "tiny"), "data.tiny.episodes: expected a positive integer, got -3", "data/raw/tiny/meta.json"),
    ("unknown backbone", lambda p: write_params(p, **{"image.compare": ["resnet", "alexnet"]}), ("featurize", "tiny", "resnet"), "image.compare.1", "data/features"),
    ("unknown regressor", lambda p: write_params(p, **{"state.compare": ["rf", "svm"]}), ("train_state", "tiny", "rf"), "state.compare.1", "data/preds"),
    ("unknown dataset", lambda p: write_params(p, datasets=["tiny", "bridge_v3"]), ("window", "tiny"), "datasets: 'bridge_v3' is not in the entries under data", "data/windows/tiny"),
    ("unknown source", lambda p: write_params(p, **{"data.tiny.source": "hdf5"}), ("fetch", "tiny"), "data.tiny.source", "data/raw/tiny/meta.json"),
    ("headline not compared", lambda p: write_params(p, **{"state.regressor": "sgd"}), ("window", "tiny"), "state.regressor: 'sgd' is not in state.compare", "data/windows/tiny"),
    ("window longer than episodes", lambda p: write_params(p, **{"window.state_history": 500}), ("window", "tiny"), "window.state_history=500 is longer than every episode", "data/windows/tiny"),
    ("dataset too small", lambda p: write_params(p, **{"window.folds": 7}), ("window", "tiny"), "8 episode(s) outside a test split, the split needs at least 9", "data/windows/tiny"),
    ("missing part", lambda p: (p / "data/raw/tiny/part-00000.parquet").unlink(), ("window", "tiny"), "data/raw/tiny/part-00000.parquet: not found", "data/windows/tiny"),
    ("missing meta.json", lambda p: (p / "data/raw/tiny/meta.json").unlink(), ("window", "tiny"), "data/raw/tiny/meta.json: not found", "data/windows/tiny"),
    ("corrupt part", lambda p: (p / "data/raw/tiny/part-00000.parquet").write_bytes(b"PAR1 not really"), ("window", "tiny"), "not a readable Parquet file", "data/windows/tiny"),
    ("missing column", lambda p: rewrite_steps(p, lambda t: t.drop_columns(["action"])), ("window", "tiny"), "missing column(s) ['action']", "data/windows/tiny"),
    ("wrong vector length", lambda p: rewrite_steps(p, lambda t: set_vectors(t, "state", lambda v: v[:, :5])), ("window", "tiny"), "column 'state' holds vectors of length 5, but its metadata names 28 state dimensions", "data/windows/tiny"),
    ("NaN in state", lambda p: rewrite_steps(p, nan_state), ("window", "tiny"), "column 'state' holds NaN or inf", "data/windows/tiny"),
    ("inf in action", lambda p: rewrite_steps(p, lambda t: set_vectors(t, "action", lambda v: v + np.inf)), ("window", "tiny"), "column 'action' holds NaN or inf", "data/windows/tiny"),
    ("undecodable image", lambda p: rewrite_steps(p, bad_image), ("featurize", "tiny", "resnet"), "the image of row 5 (episode 0, step 5) cannot be decoded", "data/features/tiny/resnet"),
    ("empty dataset", lambda p: rewrite_steps(p, lambda t: t.slice(0, 0)), ("window", "tiny"), "holds 0 rows but meta.json says 96", "data/windows/tiny"),
    ("rlds missing folder", lambda p: rlds(p, path=str(p / "nowhere")), ("fetch", "real"), "data.real.path: folder", "data/raw/real"),
    ("rlds not a dataset", lambda p: rlds(p, path=str(p)), ("fetch", "real"), "is not a TFDS dataset folder", "data/raw/real"),
    ("rlds truncated shard", truncated_shard, ("fetch", "real"), "truncated or corrupt", "data/raw/real/meta.json"),
    ("rlds unknown layout", lambda p: rlds(p, layout="oxe_kuka"), ("fetch", "real"), "layout=oxe_kuka: the dataset lacks", "data/raw/real"),
    ("rlds missing camera", lambda p: rlds(p, camera="wrist"), ("fetch", "real"), "camera=wrist: the dataset has no such camera", "data/raw/real"),
    ("weights of another architecture", wrong_arch, ("featurize", "tiny", "resnet"), "does not fit torchvision's resnet50", "data/features/tiny/resnet"),
    ("missing windows", lambda p: None, ("train_image", "tiny"), "parts.json or norm.json not found", "data/image"),
    ("damaged windows part", lambda p: damaged(p, "data/windows/tiny/part-*.parquet"), ("train_state", "tiny", "rf"),
     "damaged, not a readable Parquet file", "data/preds"),
    ("damaged windows norm.json", lambda p: damaged(p, "data/windows/tiny/norm.json"), ("train_state", "tiny", "rf"),
     "norm.json: damaged, not valid JSON", "data/preds"),
    ("damaged features meta.json", lambda p: damaged(p, "data/features/tiny/resnet/meta.json", featurize=True),
     ("train_image", "tiny"), "meta.json: damaged, not valid JSON", "data/image"),
    ("damaged features part", lambda p: damaged(p, "data/features/tiny/resnet/part-*.parquet", featurize=True),
     ("train_image", "tiny"), "damaged, not a readable Parquet file", "data/image"),
    # the windows made, the features not: what train_image reads first beside them is missing
    ("missing features", lambda p: windowed(p), ("train_image", "tiny"), "meta.json: not found; run `dvc repro` (the featurize",
     "data/image"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(project, case):
    name, breaks, (script, *args), expected, output = case
    breaks(project)
    if script == "fetch":  # as under DVC, which removes a stage's outputs before running it
        shutil.rmtree(project / "data" / "raw")
    proc = stage(project, script, *args)
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1 and expected in lines[0], proc.stderr[-2000:]
    assert not (project / output).exists()
    assert not list(project.rglob("*.tmp-*"))


def test_a_bug_in_a_stage_keeps_its_traceback_in_a_file_the_line_names(tmp_path, monkeypatch, capsys):
    """An unexpected error prints one line, exits 1, and leaves the whole traceback in a file, so
    a long run that hit it need not be repeated to report it."""
    from dmlram.core.cli import stage_main

    @stage_main
    def broken():
        raise RuntimeError("a bug deep inside")

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("DMLRAM_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exited:
        broken()
    assert exited.value.code == 1
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and line.startswith("internal error: RuntimeError: a bug deep inside")
    kept = Path(line.split("traceback in ")[1].split(";")[0])
    assert kept.is_file() and kept.parent == tmp_path / "logs"
    text = kept.read_text()
    assert "Traceback (most recent call last)" in text and 'raise RuntimeError("a bug deep inside")' in text
