import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dmlram.core.errors import ContractError
from dmlram.data.contract import Episode, encode_image, read_meta, read_steps

from memory import write_episodes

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
    table, _ = read_steps(tmp_path)
    assert table["episode"].to_pylist() == [0] * 4 + [2] * 4  # ids are the source's order: stable, gaps where dropped
    assert [e["episode"] for e in meta["episode_info"]] == [0, 2]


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
    table, meta = read_steps(tmp_path)
    assert table.schema.field("state").type == pa.list_(pa.float32(), 2)
    assert table["step"].to_pylist() == [0, 1, 2, 0, 1]
    assert meta["episodes"] == 2


def rewrite(path, table):
    pf = pq.ParquetFile(path)
    pq.write_table(table.replace_schema_metadata(pf.metadata.metadata), path)


def test_reader_rejects_missing_corrupt_and_malformed_files(tmp_path):
    with pytest.raises(ContractError, match="meta.json: not found"):
        read_meta(tmp_path)
    (tmp_path / "steps.parquet").write_bytes(b"PAR1 old layout")
    with pytest.raises(ContractError, match="single-file layout of an older version"):
        read_meta(tmp_path)
    (tmp_path / "steps.parquet").unlink()

    write_episodes(tmp_path, META, [episode(3), episode(2)])
    assert not (tmp_path / "steps.parquet").exists()
    path = tmp_path / "part-00000.parquet"
    full = pq.read_table(path)
    rewrite(path, full.drop_columns(["instruction"]))
    with pytest.raises(ContractError, match=r"missing column\(s\) \['instruction'\]"):
        read_meta(tmp_path)
    rewrite(path, full.set_column(1, "step", pa.array([0, 2, 1, 0, 1], pa.int32())))
    with pytest.raises(ContractError, match="contiguous steps"):
        read_meta(tmp_path)
    rewrite(path, full.set_column(1, "step", pa.array([0, 1, 2, 0, 1], pa.int64())))
    with pytest.raises(ContractError, match="column 'step' has type int64"):
        read_meta(tmp_path)
    rewrite(path, full.slice(0, 4))
    with pytest.raises(ContractError, match="holds 4 rows but meta.json says 5"):
        read_meta(tmp_path)
    path.write_bytes(b"PAR1 garbage")
    with pytest.raises(ContractError, match="not a readable Parquet file"):
        read_meta(tmp_path)
    path.unlink()
    with pytest.raises(ContractError, match="part-00000.parquet: not found"):
        read_meta(tmp_path)


def test_parts_concatenate_in_order_and_skip_when_finished(tmp_path):
    """Several parts read as one table in (episode, step) order; the index names each episode's
    part and offset; a part is only 'finished' under the fingerprint that wrote it."""
    meta = write_episodes(tmp_path, META, [episode(3), episode(2), episode(4)], episodes_per_part=2)
    assert [p["file"] for p in meta["parts"]] == ["part-00000.parquet", "part-00001.parquet"]
    assert [(p["first_row"], p["rows"]) for p in meta["parts"]] == [(0, 5), (5, 4)]
    assert [(e["part"], e["offset"]) for e in meta["episode_info"]] == [
        ("part-00000.parquet", 0), ("part-00000.parquet", 3), ("part-00001.parquet", 5)]
    table, _ = read_steps(tmp_path)
    assert table["episode"].to_pylist() == [0] * 3 + [1] * 2 + [2] * 4
    from dmlram.data.contract import finished_part, take_images, write_part

    assert set(take_images(tmp_path, [8, 0, 5])) == {0, 5, 8}
    summary = write_part(tmp_path, 0, META, enumerate([episode(3)]), fingerprint="abc")
    assert finished_part(tmp_path, 0, "abc") == summary
    assert finished_part(tmp_path, 0, "other params") is None and finished_part(tmp_path, 7, "abc") is None
