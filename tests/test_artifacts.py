"""Artifacts checked whole: a damaged model file stops the export (or the load) with one line
naming the file, the policy folder's manifest holds each file's sha256 and the libraries'
versions, and the state model's skops bytes depend on the model alone (two processes, one file)."""

import json
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import save_file

from dmlram.core.errors import ContractError
from dmlram.deploy.folder import FILES, MANIFEST, check_hashes, export_files, read_manifest
from dmlram.models.state import load_estimator, save_estimator

FIT_FOREST = """
import sys
import numpy as np
from sklearn.ensemble import RandomForestRegressor
from dmlram.models.state import save_estimator
rng = np.random.default_rng(0)
x, y = rng.normal(size=(200, 5)), rng.normal(size=(200, 2))
save_estimator(RandomForestRegressor(n_estimators=4, random_state=0, n_jobs=2).fit(x, y), sys.argv[1])
"""


def model_files(tmp_path):
    from sklearn.ensemble import RandomForestRegressor

    rng = np.random.default_rng(0)
    for key in ("image_head", "fusion"):
        save_file({"w": rng.normal(size=(8, 4)).astype(np.float32)}, str(tmp_path / f"{key}.safetensors"),
                  metadata={"dmlram": "{}"})
    save_estimator(RandomForestRegressor(n_estimators=3, random_state=0).fit(rng.normal(size=(50, 3)), rng.normal(size=50)),
                   tmp_path / "state.skops")
    return {"image_head": tmp_path / "image_head.safetensors", "fusion": tmp_path / "fusion.safetensors",
            "state_model": tmp_path / "state.skops"}


def truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_export_records_every_file_hash_and_the_library_versions(tmp_path):
    manifest = export_files(tmp_path / "policy", model_files=model_files(tmp_path), norm={"a": 1}, manifest={})
    assert set(manifest["sha256"]) == {FILES[k] for k in ("image_head", "state_model", "fusion", "norm")}
    assert set(manifest["versions"]) == {"torch", "safetensors", "scikit-learn", "skops"}
    assert read_manifest(tmp_path / "policy") == manifest
    check_hashes(tmp_path / "policy", manifest, ["image_head", "state_model", "fusion", "norm"])


@pytest.mark.parametrize("damaged", ["state_model", "image_head"])
@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_export_opens_what_it_copies_and_stops_at_a_damaged_file(tmp_path, damaged, how):
    files = model_files(tmp_path)
    path = files[damaged]
    if how == "truncated":
        truncate(path)
    else:
        path.write_bytes(b"" if how == "empty" else b"\x13garbage" * 50)
    with pytest.raises(ContractError, match=f"the {damaged} file cannot be read") as err:
        export_files(tmp_path / "policy", model_files=files, norm={}, manifest={})
    assert "\n" not in str(err.value)
    assert not (tmp_path / "policy").exists()  # nothing half-written


def test_a_file_changed_after_export_is_refused_by_its_hash(tmp_path):
    manifest = export_files(tmp_path / "policy", model_files=model_files(tmp_path), norm={"a": 1}, manifest={})
    (tmp_path / "policy" / FILES["norm"]).write_text(json.dumps({"a": 2}))
    with pytest.raises(ContractError, match="sha256 is not the one"):
        check_hashes(tmp_path / "policy", manifest, ["norm"])
    (tmp_path / "policy" / MANIFEST).write_text("\x00garbage")
    with pytest.raises(ContractError, match="cannot be read"):
        read_manifest(tmp_path / "policy")


@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_a_damaged_state_model_is_one_line_naming_it(tmp_path, how):
    path = model_files(tmp_path)["state_model"]
    if how == "truncated":
        truncate(path)
    else:
        path.write_bytes(b"" if how == "empty" else b"PK\x03\x04 not really a zip" * 20)
    with pytest.raises(ContractError, match=str(path)):
        load_estimator(path)


def test_the_same_forest_fitted_in_two_processes_is_the_same_skops_bytes(tmp_path):
    """What DVC needs: a re-run in another process writes the same bytes, so nothing downstream re-runs."""
    for name in ("a", "b"):
        subprocess.run([sys.executable, "-c", FIT_FOREST, str(tmp_path / f"{name}.skops")], check=True)
    assert (tmp_path / "a.skops").read_bytes() == (tmp_path / "b.skops").read_bytes()
    assert load_estimator(tmp_path / "a.skops").n_estimators == 4
