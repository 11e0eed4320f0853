import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dmlram.contract import Episode, encode_image, read_meta, read_steps, write_episodes
from dmlram.errors import ContractError

META = {"dataset": "t", "source": "test", "state_names": ["a", "b"], "action_names": ["x", "y", "z"],
        "image_shape": [8, 8, 3]}


def episode(n=4, **kw) -> Episode:
    rgb = np.zeros((8, 8, 3), np.uint8)
    base = dict(images=[encode_image(rgb)] * n, state=np.ones((n, 2), np.float32), action=np.zeros((n, 3), np.float32))
    return Episode(**{**base, **kw})


BAD = {
    "short state vector": (episode(state=np.ones((4, 1), np.float32)), "state has shape"),
    "long action vector": (episode(action=np.zeros((4, 4), np.float32)), "action has shape"),
    "NaN in state": (episode(state=np.array([[1, 1], [np.nan, 1], [1, 1], [1, 1]], np.float32)), "state has a non-finite value"),
    "inf in action": (episode(action=np.array([[0, 0, 0], [0, 0, 0], [0, np.inf, 0], [0, 0, 0]], np.float32)), "action has a non-finite value (NaN or inf) at step 2"),
    "undecodable image": (episode(images=[b"not a jpeg"] * 4), "image at step 0 cannot be decoded"),
    "wrong image size": (episode(images=[encode_image(np.zeros((9, 8, 3), np.uint8))] * 4), "image at step 0 is (9, 8, 3)"),
    "no steps": (episode(n=0, state=np.zeros((0, 2)), action=np.zeros((0, 3))), "no steps"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_episode_dropped_with_reason(tmp_path, case):
    bad, reason = BAD[case]
    meta = write_episodes(tmp_path, META, [episode(), bad, episode()], on_bad="drop")
    assert meta["episodes"] == 2 and meta["steps"] == 8
    assert len(meta["dropped"]) == 1 and reason in meta["dropped"][0]["reason"]
    assert json.loads((tmp_path / "meta.json").read_text())["dropped"] == meta["dropped"]
    table, _ = read_steps(tmp_path / "steps.parquet")
    assert table["episode"].to_pylist() == [0] * 4 + [1] * 4  # renumbered, contiguous


@pytest.mark.parametrize("case", list(BAD))
def test_bad_episode_stops_the_stage_and_leaves_nothing(tmp_path, case):
    bad, reason = BAD[case]
    with pytest.raises(ContractError, match="on_bad_episode") as err:
        write_episodes(tmp_path, META, [episode(), bad], on_bad="fail")
    assert reason in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_all_episodes_bad_is_an_error_with_no_output(tmp_path):
    with pytest.raises(ContractError, match="no usable episode"):
        write_episodes(tmp_path, META, [BAD["NaN in state"][0]])
    assert list(tmp_path.iterdir()) == []


def test_round_trip_types(tmp_path):
    write_episodes(tmp_path, META, [episode(3), episode(2)])
    table, meta = read_steps(tmp_path / "steps.parquet")
    assert table.schema.field("state").type == pa.list_(pa.float32(), 2)
    assert table["step"].to_pylist() == [0, 1, 2, 0, 1]
    assert meta["episodes"] == 2


def rewrite(path, table):
    pf = pq.ParquetFile(path)
    pq.write_table(table.replace_schema_metadata(pf.metadata.metadata), path)


def test_reader_rejects_missing_corrupt_and_malformed_files(tmp_path):
    with pytest.raises(ContractError, match="not found"):
        read_meta(tmp_path / "steps.parquet")
    (tmp_path / "steps.parquet").write_bytes(b"PAR1 garbage")
    with pytest.raises(ContractError, match="not a readable Parquet file"):
        read_meta(tmp_path / "steps.parquet")

    write_episodes(tmp_path, META, [episode(3), episode(2)])
    path = tmp_path / "steps.parquet"
    full = pq.read_table(path)
    rewrite(path, full.drop_columns(["instruction"]))
    with pytest.raises(ContractError, match=r"missing column\(s\) \['instruction'\]"):
        read_meta(path)
    rewrite(path, full.set_column(1, "step", pa.array([0, 2, 1, 0, 1], pa.int32())))
    with pytest.raises(ContractError, match="contiguous steps"):
        read_meta(path)
    rewrite(path, full.set_column(1, "step", pa.array([0, 1, 2, 0, 1], pa.int64())))
    with pytest.raises(ContractError, match="column 'step' has type int64"):
        read_meta(path)
    pq.write_table(full.replace_schema_metadata({}), path)
    with pytest.raises(ContractError, match="no dmlram metadata"):
        read_meta(path)
