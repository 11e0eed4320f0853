"""MSE, MAE and RMSE on the test episodes, per action dimension, with bootstrap intervals over
episodes (rows of one episode are not independent, so episodes are the resampling unit)."""

from __future__ import annotations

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


def score(pred: np.ndarray, target: np.ndarray, episodes: np.ndarray, action_std: np.ndarray,
          names: list[str], draws: np.ndarray, ci: float) -> dict:
    """pred and target on the standardised scale; raw-unit errors are err * action_std."""
    err = pred - target
    raw = err * action_std
    out = _summary(err)
    boot = _boot(*_per_episode(err, episodes), draws)
    out["ci95"] = {k: _interval(v, ci) for k, v in boot.items()}
    out["raw"] = _summary(raw)
    out["per_dimension"] = {
        name: {**_summary(err[:, i : i + 1]), "raw": _summary(raw[:, i : i + 1])} for i, name in enumerate(names)
    }
    return out


def paired_difference(pred_a, pred_b, target, episodes, draws, ci) -> dict:
    """MSE(a) - MSE(b) on the standardised scale, with a paired bootstrap interval.
    Negative means a is better; `a_better` is True when the whole interval is below 0."""
    ba = _boot(*_per_episode(pred_a - target, episodes), draws)["mse"]
    bb = _boot(*_per_episode(pred_b - target, episodes), draws)["mse"]
    diff = float(((pred_a - target) ** 2).mean() - ((pred_b - target) ** 2).mean())
    lo, hi = _interval(ba - bb, ci)
    return {"mse_difference": diff, "ci95": [lo, hi], "a_better": bool(hi < 0), "b_better": bool(lo > 0)}
