"""MSE, MAE and RMSE on the test episodes, per action dimension, with bootstrap intervals over
episodes (rows of one episode are not independent, so episodes are the resampling unit)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _per_episode(err: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sums of squared and absolute errors (over rows and dims) and row counts, per episode."""
    uniq, inv = np.unique(episodes, return_inverse=True)
    se = np.bincount(inv, weights=(err ** 2).sum(1), minlength=len(uniq))
    ae = np.bincount(inv, weights=np.abs(err).sum(1), minlength=len(uniq))
    n = np.bincount(inv, minlength=len(uniq)) * err.shape[1]
    return se, ae, n


def bootstrap_draws(n_episodes: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n_episodes) episode indices drawn with replacement; shared by every model so
    differences between models are paired."""
    return np.random.default_rng(seed).integers(0, n_episodes, size=(n_boot, n_episodes))


def _boot(se, ae, n, draws):
    mse = se[draws].sum(1) / n[draws].sum(1)
    mae = ae[draws].sum(1) / n[draws].sum(1)
    return {"mse": mse, "mae": mae, "rmse": np.sqrt(mse)}


def _interval(values: np.ndarray, ci: float) -> list[float]:
    lo, hi = np.quantile(values, [(1 - ci) / 2, 1 - (1 - ci) / 2])
    return [float(lo), float(hi)]


def _summary(err: np.ndarray) -> dict:
    mse = float((err ** 2).mean())
    return {"mse": mse, "mae": float(np.abs(err).mean()), "rmse": float(np.sqrt(mse))}


@dataclass
class Scored:
    """One model's test predictions reduced to its scores and to what pairing it with another
    model needs (per-episode sums of squared errors and counts, its MSE): evaluate keeps these
    and drops the predictions, so it holds one model's predictions at a time."""

    scores: dict
    se: np.ndarray  # per test episode (in np.unique order): sum of squared errors
    n: np.ndarray  # per test episode: errors summed (rows x action dimensions)
    mse: np.floating  # as computed (float32 for float32 predictions), so differences round as before


def score_errors(pred: np.ndarray, target: np.ndarray, episodes: np.ndarray, action_std: np.ndarray,
                 names: list[str], draws: np.ndarray, ci: float) -> Scored:
    """pred and target on the standardised scale; raw-unit errors are err * action_std."""
    err = pred - target
    raw = err * action_std
    out = _summary(err)
    se, ae, n = _per_episode(err, episodes)
    boot = _boot(se, ae, n, draws)
    out["ci95"] = {k: _interval(v, ci) for k, v in boot.items()}
    out["raw"] = _summary(raw)
    out["per_dimension"] = {
        name: {**_summary(err[:, i : i + 1]), "raw": _summary(raw[:, i : i + 1])} for i, name in enumerate(names)
    }
    return Scored(out, se, n, (err ** 2).mean())


def paired(a: Scored, b: Scored, draws: np.ndarray, ci: float) -> dict:
    """MSE(a) - MSE(b) on the standardised scale, with a paired bootstrap interval (the same
    episode draws for both). Negative means a is better; `a_better` is True when the whole
    interval is below 0."""
    diff = float(a.mse - b.mse)
    lo, hi = _interval(a.se[draws].sum(1) / a.n[draws].sum(1) - b.se[draws].sum(1) / b.n[draws].sum(1), ci)
    return {"mse_difference": diff, "ci95": [lo, hi], "a_better": bool(hi < 0), "b_better": bool(lo > 0)}


def paired_difference(pred_a, pred_b, target, episodes, draws, ci) -> dict:
    """`paired` of two models' predictions of the same rows."""
    def reduce(pred):
        err = pred - target
        se, _, n = _per_episode(err, episodes)
        return Scored({}, se, n, (err ** 2).mean())

    return paired(reduce(pred_a), reduce(pred_b), draws, ci)
