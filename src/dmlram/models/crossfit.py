"""Out-of-fold predictions on train, and a refit on all of train for val and test, for each of a
model's training replicates.

Every prediction for a train row comes from a model fitted without that row's episode (its fold
held out); val and test rows are predicted by the model refitted on all train episodes. The
fusion stage learns only from the train rows' out-of-fold predictions.

A model is trained `seeds` times (params), replicate r with the seeds of `replicate_seed(seed,
r)`: its folds and refit differ from the other replicates' only in their seeds (initial weights,
dropout, data order, the forest's bootstrap), so the spread between replicates is the training
noise that evaluation's intervals include. A fusion's replicate r is fitted on replicate r of its
inputs. Replicate 0 is the model saved, exported and rolled out.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from dmlram.core.errors import ContractError
from dmlram.core.params import replicate_seed
from dmlram.data.windows import WindowIndex, Windows

log = logging.getLogger(__name__)

# fit(train_rows, val_rows, seed) -> fitted; predict(fitted, rows) -> (len(rows), A) standardised.
# `fitted` is whatever the model kind returns (an estimator, or training.Fitted with its curves).
Fitted = TypeVar("Fitted")
FitFn = Callable[[np.ndarray, np.ndarray, int], Fitted]
PredictFn = Callable[[Fitted, np.ndarray], np.ndarray]


@dataclass
class CrossFitResult(Generic[Fitted]):
    preds: np.ndarray  # (N, A) for every window row: out-of-fold on train, the refit's elsewhere
    produced_by: np.ndarray  # (N,) the fold whose model predicted each row; -1 = the refit
    final: Fitted  # what `fit` returned for the refit on all train episodes
    per_fold: dict[int, Fitted]  # what `fit` returned for each fold


def crossfit(windows: Windows | WindowIndex, fit: FitFn[Fitted], predict: PredictFn[Fitted], *, seed: int,
             label: str = "") -> CrossFitResult[Fitted]:
    """Fit once per fold (predicting its held-out train rows) and once on all of train."""
    n, dim = len(windows), len(windows.norm["action_mean"])
    preds = np.full((n, dim), np.nan, np.float32)
    source = np.full(n, -1, np.int32)
    train = windows.mask("train")
    val_rows = np.flatnonzero(windows.mask("val"))
    per_fold = {}
    for k in sorted(set(windows.fold[train].tolist())):
        fit_rows = np.flatnonzero(train & (windows.fold != k))
        held = np.flatnonzero(train & (windows.fold == k))
        per_fold[k] = fit(fit_rows, val_rows, seed + 1 + k)
        preds[held] = predict(per_fold[k], held)
        source[held] = k
        log.info("%s fold %d: fitted on %d rows, predicted %d held-out rows", label, k, len(fit_rows), len(held))
    final = fit(np.flatnonzero(train), val_rows, seed)
    rest = np.flatnonzero(~train)
    preds[rest] = predict(final, rest)
    if not np.isfinite(preds).all():
        raise ContractError(f"{label}: a prediction is missing or not finite")
    return CrossFitResult(preds, source, final, per_fold)


def lean(result: CrossFitResult) -> CrossFitResult:
    """The result without its fitted models (what a forked worker sends back to the stage):
    `final` becomes its summary() where it has one, the folds' models are dropped."""
    summary = result.final.summary() if hasattr(result.final, "summary") else None
    return CrossFitResult(result.preds, result.produced_by, summary, {})


def crossfit_replicate(windows: Windows | WindowIndex, model, *, seed: int, replicate: int, label: str,
                       keep: Callable[[Fitted], None]) -> tuple[CrossFitResult, float]:
    """`crossfit` of `model` (its fit and predict) for one training replicate, timed: (the lean
    result, seconds). Replicate 0's refit is handed to `keep` first (the stage saves it and its
    curves: the model it exports); the other replicates only give their predictions."""
    start = time.perf_counter()
    result = crossfit(windows, model.fit, model.predict, seed=replicate_seed(seed, replicate),
                      label=f"{label} replicate {replicate}")
    if replicate == 0:
        keep(result.final)
    return lean(result), round(time.perf_counter() - start, 3)


def refit_replicate(windows: Windows | WindowIndex, model, *, seed: int, replicate: int, label: str) -> CrossFitResult:
    """One training replicate fitted on all train episodes only, predicting every row (no fold:
    for a model nothing stacks on, whose train rows nobody scores): produced_by is -1 everywhere."""
    rows = np.arange(len(windows))
    final = model.fit(np.flatnonzero(windows.mask("train")), np.flatnonzero(windows.mask("val")),
                      replicate_seed(seed, replicate))
    preds = model.predict(final, rows)
    if not np.isfinite(preds).all():
        raise ContractError(f"{label} replicate {replicate}: a prediction is not finite")
    return CrossFitResult(preds, np.full(len(rows), -1, np.int32), final, {})


Key = TypeVar("Key")


def fit_replicates(keys: list[Key], seeds: int, fit_one: Callable[[Key, int], tuple[CrossFitResult, float]],
                   workers: int | None = None) -> tuple[dict[Key, list[CrossFitResult]], dict[Key, list[float]]]:
    """fit_one(key, replicate) -> (result, seconds) for every model key and replicate, in forked
    workers of one thread each, up to one per core or `workers` (`parallel_map`; each fit is what it
    is alone, so the outputs do not depend on the number of workers). Returns ({key: results by
    replicate}, {key: seconds by replicate})."""
    from dmlram.core.parallel import parallel_map

    jobs = [(key, r) for key in keys for r in range(seeds)]
    results: dict = {key: [None] * seeds for key in keys}
    seconds: dict = {key: [None] * seeds for key in keys}
    for (key, r), (result, s) in zip(jobs, parallel_map(lambda job: fit_one(*job), jobs, workers)):
        results[key][r], seconds[key][r] = result, s
    return results, seconds


def refit_replicates(models: dict[str, Callable[[], object]], windows: Windows, *, seed: int, seeds: int,
                     label: str, workers: int | None = None
                     ) -> tuple[dict[str, list[CrossFitResult]], dict[str, list[float]]]:
    """`refit_replicate` of every model (name -> a function that makes its fit/predict kind) and
    replicate, through `fit_replicates`: ({name: results by replicate}, {name: seconds}), each
    result with its Fitted as `final` (for the stage to save replicate 0's)."""
    def fit_one(name: str, replicate: int) -> tuple[CrossFitResult, float]:
        start = time.perf_counter()
        result = refit_replicate(windows, models[name](), seed=seed, replicate=replicate, label=f"{label}/{name}")
        return result, round(time.perf_counter() - start, 3)

    return fit_replicates(list(models), seeds, fit_one, workers)


def save_refits(out, dataset: str, name: str, windows: Windows, results: list[CrossFitResult], info: dict) -> None:
    """Into a stage's output folder `out`: replicate 0's network and curves, and every replicate's
    predictions, of a model fitted by `refit_replicates`; `info` (what the files record) gains the
    replicates' fit summaries."""
    from dmlram.core import layout
    from dmlram.data.preds import write_preds
    from dmlram.models.training import log_curves

    first = results[0].final
    info = {**info, "refit": first.summary(), "refit_replicates": [r.final.summary() for r in results]}
    first.model.save(out / layout.model_path(dataset, name).name, info)
    log_curves(layout.curves_dir(dataset, name), first, f"{dataset}/{name}")
    write_preds(out / layout.preds_path(dataset, name).name, windows, [lean(r) for r in results], info)
