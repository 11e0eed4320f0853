import numpy as np
import pytest

from dmlram.data.contract import read_steps
from dmlram.models.crossfit import crossfit
from dmlram.models.state import StateModel

from conftest import section
from memory import build_windows


def windows(tiny_steps):
    steps, meta = read_steps(tiny_steps[0])
    return build_windows(steps, meta, section("window", folds=3), seed=0)


def test_out_of_fold_predictions_never_come_from_a_model_that_saw_the_episode(tiny_steps):
    w = windows(tiny_steps)
    fitted_on = []

    def fit(rows, val_rows, seed):
        fitted_on.append(set(w.episode[rows]))
        assert not set(w.episode[rows]) & set(w.episode[w.split != "train"])  # never val/test
        return len(fitted_on) - 1

    def predict(model, rows):
        return np.full((len(rows), w.target.shape[1]), model, np.float32)

    result = crossfit(w, fit, predict, seed=0)
    preds, produced_by = result.preds, result.produced_by
    train = w.split == "train"
    for row in np.flatnonzero(train):
        model = int(preds[row, 0])
        assert w.episode[row] not in fitted_on[model]
        assert produced_by[row] == w.fold[row]
    refit = len(fitted_on) - 1
    assert (preds[~train, 0] == refit).all() and fitted_on[refit] == set(w.episode[train])


def test_refitting_one_fold_independently_reproduces_its_predictions(tiny_steps):
    w = windows(tiny_steps)
    model = StateModel("rf", w, section("state"))
    preds = crossfit(w, model.fit, model.predict, seed=0).preds
    k = 1
    train = w.split == "train"
    held = np.flatnonzero(train & (w.fold == k))
    alone = StateModel("rf", w, section("state"))
    m = alone.fit(np.flatnonzero(train & (w.fold != k)), np.flatnonzero(w.split == "val"), seed=0 + 1 + k)
    assert np.allclose(alone.predict(m, held), preds[held])


def test_forest_fits_on_a_bounded_seeded_subsample_of_train_rows(tiny_steps):
    w = windows(tiny_steps)
    state = section("state")
    limit = 50
    bounded = StateModel("rf", w, state.model_copy(update={"rf": state.rf.model_copy(update={"max_rows": limit})}))
    train = np.flatnonzero(w.split == "train")
    assert len(train) > limit
    rows = bounded.rows_for_fit(train, seed=3)
    assert len(rows) == limit and set(rows) <= set(train) and np.all(np.diff(rows) > 0)
    assert np.array_equal(rows, bounded.rows_for_fit(train, seed=3))  # seeded: the same rows again
    assert not np.array_equal(rows, bounded.rows_for_fit(train, seed=4))
    bounded.fit(train, np.flatnonzero(w.split == "val"), seed=3)
    assert bounded.fit_rows == [{"available": len(train), "used": limit}]
    unbounded = StateModel("sgd", w, state)  # the bound is the forest's only
    assert np.array_equal(unbounded.rows_for_fit(train, seed=3), train)


def test_replicates_differ_only_in_their_seeds_and_a_forest_predicts_a_few_rows_bit_for_bit(tiny_steps):
    """Replicate r's fits use their own seeds (replicate_seed), never another replicate's; and
    predict_in_order (the closed loop's per-step path) gives a forest's own predict to the bit."""
    from sklearn.ensemble import RandomForestRegressor

    from dmlram.models.crossfit import replicate_seed
    from dmlram.models.state import predict_in_order

    seeds_used = []
    w = windows(tiny_steps)

    def fit(rows, val_rows, seed):
        seeds_used.append(seed)
        return seed

    for r in range(3):
        crossfit(w, fit, lambda m, rows: np.zeros((len(rows), w.target.shape[1]), np.float32), seed=replicate_seed(7, r))
    assert len(set(seeds_used)) == len(seeds_used) == 3 * 4  # 3 folds + the refit, per replicate
    assert replicate_seed(7, 0) == 7  # replicate 0 is the model the seed alone gave

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(200, 6)), rng.normal(size=(200, 3))
    for forest in (RandomForestRegressor(n_estimators=20, random_state=0, n_jobs=1).fit(x, y),
                   RandomForestRegressor(n_estimators=20, random_state=0, n_jobs=1).fit(x, y[:, 0])):
        few = x[:4].astype(np.float64)
        assert np.array_equal(predict_in_order(forest, few), forest.predict(few))
        assert predict_in_order(forest, few).dtype == forest.predict(few).dtype



def test_a_forest_s_predictions_do_not_depend_on_which_thread_finishes_first(tiny_steps, monkeypatch):
    """The state model fits its forest on every core (n_jobs=-1), whose own predict would then sum
    the trees in the order its threads finish: the last bits changed between runs, and DVC re-ran
    what read them. StateModel.predict sums them in their order: a one-thread predict's bits."""
    from sklearn.ensemble import RandomForestRegressor

    w = windows(tiny_steps)
    model = StateModel("rf", w, section("state"))
    train, test = np.flatnonzero(w.split == "train"), np.flatnonzero(w.split == "test")
    forest = model.fit(train, np.flatnonzero(w.split == "val"), seed=0)
    assert forest.n_jobs == -1  # what the fit uses: the predictions below must not
    want = forest.set_params(n_jobs=1).predict(model.xy(test)[0]).astype(np.float32)
    forest.set_params(n_jobs=-1)
    monkeypatch.setattr(RandomForestRegressor, "predict", lambda *a, **k: pytest.fail("threaded predict"))
    assert np.array_equal(model.predict(forest, test), want)


REFITS_HERE_AND_THERE = """
import sys

import numpy as np
import torch

sys.path.insert(0, "tests")
from conftest import section
from memory import build_windows

from dmlram.data.contract import read_steps
from dmlram.models.crossfit import refit_replicates
from dmlram.models.fusion import FusionModel

steps, meta = read_steps(sys.argv[1])
w = build_windows(steps, meta, section("window", folds=3), seed=0)
rng = np.random.default_rng(0)
noisy = {name: (w.target + rng.normal(scale=s, size=w.target.shape)).astype(np.float32) for name, s in (("a", 0.3), ("b", 1.0))}
hp = section("fusion").model_copy(update={"epochs": 4})
kinds = {name: (lambda x=x: FusionModel(x, x[:, ::-1].copy(), w.target, hp)) for name, x in noisy.items()}
apart, _ = refit_replicates(kinds, w, seed=5, seeds=2, label="t", workers=2)  # forked before any backward here
torch.set_num_threads(1)  # as each worker runs
here, _ = refit_replicates(kinds, w, seed=5, seeds=2, label="t", workers=1)
for name in kinds:
    for r in range(2):
        assert np.array_equal(apart[name][r].preds, here[name][r].preds), (name, r)
        assert apart[name][r].final.history == here[name][r].final.history, (name, r)
    assert not np.array_equal(here[name][0].preds, here[name][1].preds)  # two replicates, two seeds
print("same bits")
"""


def test_refit_replicates_in_workers_are_what_each_fit_gives_in_this_process(tiny_steps):
    """train_spatial and train_end_to_end fit their (model, replicate) jobs in forked one-thread
    workers: the predictions and curves must be the bytes of the same fits run one by one in the
    parent. In a fresh interpreter: torch refuses autograd in a process forked after its parent
    ran a backward pass, and this test process may have trained already."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", REFITS_HERE_AND_THERE, str(tiny_steps[0])], cwd=root,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "same bits" in proc.stdout, proc.stderr[-2000:]
