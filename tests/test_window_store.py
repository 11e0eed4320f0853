"""Windows streamed from their parts (windows.WindowStore over parts.PartCache): the same rows as
reading them whole with a bounded number of parts held, and the state regressors trained from
the store: the forest's numbers do not depend on it, and the streamed SGD (partial_fit over
batches in a shuffle-buffer order) learns what SGDRegressor.fit learns from all rows at once."""

import numpy as np
import pytest
from sklearn.linear_model import SGDRegressor
from sklearn.multioutput import MultiOutputRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from dmlram.core.errors import ContractError
from dmlram.data.preds import read_preds, write_preds
from dmlram.data.windows import WindowStore, read_window_index, read_windows, state_features
from dmlram.models.crossfit import CrossFitResult, crossfit
from dmlram.models.state import STATE_COLUMNS, StateModel

from conftest import section
from memory import in_memory


@pytest.fixture(scope="module")
def parted(tiny_in_parts):
    """The tiny dataset's windows in 4 parts."""
    return tiny_in_parts[1]


def test_take_gives_the_stored_rows_in_any_order_holding_at_most_the_cache(parted):
    whole = read_windows(parted)
    store = WindowStore(parted, ["state", "target", "episode"], cache_parts=1)
    assert len(store.parts.offsets) - 1 == 4 and len(store) == len(whole)
    rows = np.random.default_rng(0).permutation(len(whole))[:60]
    taken = store.take(rows)
    assert np.array_equal(taken["state"], whole.state[rows]) and np.array_equal(taken["target"], whole.target[rows])
    assert np.array_equal(taken["episode"], whole.episode[rows])
    assert store.parts.held == 1 and store.parts.reads >= 4
    assert store.take(np.array([], np.int64))["state"].shape == (0, whole.state.shape[1])
    with pytest.raises(IndexError, match="outside"):
        store.take(np.array([len(whole)]))
    index = read_window_index(parted)  # what cross-fitting needs, without the data
    assert np.array_equal(index.split, whole.split) and np.array_equal(index.fold, whole.fold)


def test_one_split_is_read_alone_from_windows_and_predictions(parted, tmp_path):
    whole = read_windows(parted)
    test = whole.mask("test")
    only = read_windows(parted, split="test")
    for name in ("episode", "step", "frame_rows", "state", "target", "prev_action", "action"):
        assert np.array_equal(getattr(only, name), getattr(whole, name)[test]), name
    assert set(only.split) == {"test"} and only.norm == whole.norm
    index = read_window_index(parted)
    preds = np.random.default_rng(0).normal(size=(len(whole), 7)).astype(np.float32)
    write_preds(tmp_path / "p.parquet", index, CrossFitResult(preds, np.full(len(whole), -1, np.int32), None, {}), {})
    assert np.array_equal(read_preds(tmp_path / "p.parquet", only, split="test")[0], preds[test][None])
    # several replicates: (R, N, A), each in row order
    results = [CrossFitResult(preds + k, np.full(len(whole), -1, np.int32), None, {}) for k in range(3)]
    write_preds(tmp_path / "r.parquet", index, results, {})
    read, info = read_preds(tmp_path / "r.parquet", only, split="test", replicates=3)
    assert info["replicates"] == 3 and np.array_equal(read, np.stack([preds[test] + k for k in range(3)]))
    one, _ = read_preds(tmp_path / "r.parquet", only, split="test", replicate=2)  # one replicate, read alone
    assert np.array_equal(one, preds[test] + 2)
    with pytest.raises(ContractError, match="r.parquet: has replicates 0..2, not 3"):
        read_preds(tmp_path / "r.parquet", only, replicate=3)
    with pytest.raises(ContractError, match="r.parquet: holds 3 training replicate.*seeds: 2"):
        read_preds(tmp_path / "r.parquet", only, split="test", replicates=2)
    # the val rows are not the test rows: refused, naming the file
    with pytest.raises(ContractError, match="p.parquet: .* do not match the .* window val rows"):
        read_preds(tmp_path / "p.parquet", only, split="val")


def test_the_forest_gives_the_same_predictions_from_the_store_as_from_memory(parted):
    state = section("state")
    whole = in_memory(read_windows(parted))
    from_memory = crossfit(whole, *(lambda m: (m.fit, m.predict))(StateModel("rf", whole, state)), seed=0).preds
    store = WindowStore(parted, STATE_COLUMNS, cache_parts=1)
    streamed = crossfit(read_window_index(parted), *(lambda m: (m.fit, m.predict))(StateModel("rf", store, state)), seed=0)
    assert np.array_equal(streamed.preds, from_memory)
    assert store.parts.held == 1


def test_streamed_sgd_learns_what_sgdregressor_fit_learns_holding_its_buffer(parted, monkeypatch):
    import dmlram.models.state

    monkeypatch.setattr(dmlram.models.state, "BATCH_ROWS", 16)  # many batches per epoch, even here
    state = section("state")
    sgd = state.model_copy(update={"sgd": state.sgd.model_copy(update={"buffer_parts": 1})})
    whole = read_windows(parted)
    train, test = np.flatnonzero(whole.split == "train"), np.flatnonzero(whole.split != "train")
    store = WindowStore(parted, STATE_COLUMNS, cache_parts=2)
    seen = []
    take = store.take
    store.take = lambda rows: (seen.append(len(np.unique(store.part_of(rows)))), take(rows))[1]
    model = StateModel("sgd", store, sgd)
    fitted = model.fit(train, test, seed=0)
    epochs = model.fit_rows[-1]["epochs"]
    # a batch spans at most two groups of the buffer (one part each), and a part is read once per
    # pass (the scaler's, then each epoch's): the cache of 2 parts never thrashes
    assert max(seen) <= 2 and store.parts.held <= 2
    assert store.parts.reads <= 4 * (1 + max(epochs))

    p = state.sgd
    x = state_features(whole.state, whole.norm["state_history"])
    reference = make_pipeline(StandardScaler(), MultiOutputRegressor(SGDRegressor(
        alpha=p.alpha, max_iter=p.max_iter, tol=p.tol, eta0=p.eta0, random_state=0))).fit(x[train], whole.target[train])
    mse = lambda pred: float(np.mean((pred - whole.target[test]) ** 2))  # noqa: E731
    ours, theirs = mse(model.predict(fitted, test)), mse(reference.predict(x[test]))
    assert ours <= 1.05 * theirs, (ours, theirs)
    # fit's stopping rule fired for every dimension: after n_iter_no_change (5) epochs without gain, long
    # before max_iter (here ours stopped after 10-46 epochs, fit's after 17-100: its loss is per sample)
    assert all(6 <= e < p.max_iter // 4 for e in epochs), epochs
    scaler = fitted[0]  # the scaler saw every train row once, in batches: the same statistics as fit's
    assert np.allclose(scaler.mean_, reference[0].mean_, rtol=1e-5, atol=1e-6)
    assert np.allclose(scaler.scale_, reference[0].scale_, rtol=1e-4)
