"""MSE, MAE and RMSE on the test episodes, per action dimension, averaged over a model's training
replicates (the `seeds` parameter), with two-level bootstrap intervals: each resample draws test
episodes with replacement (rows of one episode are not independent, so episodes are the unit)
and, independently, the model's replicates with replacement, and averages the drawn replicates'
scores on the drawn episodes. The interval so holds both the test set's sampling noise and the
training noise (initial weights, dropout, the forest's bootstrap) of the seeds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dmlram.data.contract import GRIPPER, GRIPPER_THRESHOLD

CI_LEVEL = 0.95  # every interval's level: the keys say ci95, and the tests beside them are at 1 - CI_LEVEL


def _per_episode(err: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sums of squared and absolute errors (over rows and dims) and row counts, per episode."""
    uniq, inv = np.unique(episodes, return_inverse=True)
    se = np.bincount(inv, weights=(err ** 2).sum(1), minlength=len(uniq))
    ae = np.bincount(inv, weights=np.abs(err).sum(1), minlength=len(uniq))
    n = np.bincount(inv, minlength=len(uniq)) * err.shape[1]
    return se, ae, n


@dataclass(frozen=True)
class Draws:
    """The resamples every model shares, so that differences between models are paired (the
    same episodes, and replicate r of one model beside replicate r of the other: replicate r of
    a fusion is trained on replicate r of its inputs).
    episodes: (n_boot, n_episodes) episode indices drawn with replacement;
    seeds: (n_boot, max_replicates) uniforms in [0, 1): a model with R replicates draws
    floor(u * R) from the first R columns (a deterministic baseline, R = 1, always its one)."""

    episodes: np.ndarray
    seeds: np.ndarray

    def replicates(self, n: int) -> np.ndarray:
        if n > self.seeds.shape[1]:
            raise ValueError(f"{n} replicates, but the draws were made for at most {self.seeds.shape[1]}")
        return np.minimum((self.seeds[:, :n] * n).astype(np.int64), n - 1)


def bootstrap_draws(n_episodes: int, n_boot: int, seed: int, max_replicates: int = 1) -> Draws:
    """The episode draws (as before seeds were resampled: the same for a given seed) and,
    from a stream of their own, the replicate draws."""
    episodes = np.random.default_rng(seed).integers(0, n_episodes, size=(n_boot, n_episodes))
    seeds = np.random.default_rng([seed, 1]).random((n_boot, max_replicates))
    return Draws(episodes, seeds)


def _boot(per_episode: np.ndarray, n: np.ndarray, draws: Draws) -> np.ndarray:
    """(n_boot, R): replicate r's error mean over each resample's episodes; per_episode (R, E)."""
    e = draws.episodes
    return (per_episode[:, e].sum(-1) / n[e].sum(-1)).T


def _over_drawn_replicates(values: np.ndarray, draws: Draws) -> np.ndarray:
    """(n_boot,): each resample's mean over its drawn replicates of `values` (n_boot, R)."""
    idx = draws.replicates(values.shape[1])
    return np.take_along_axis(values, idx, axis=1).mean(1)


def _interval(values: np.ndarray, ci: float) -> list[float]:
    lo, hi = np.quantile(values, [(1 - ci) / 2, 1 - (1 - ci) / 2])
    return [float(lo), float(hi)]


def _summary(err: np.ndarray) -> dict:
    mse = float((err ** 2).mean())
    return {"mse": mse, "mae": float(np.abs(err).mean()), "rmse": float(np.sqrt(mse))}


def _mean_of(summaries: list[dict]) -> dict:
    return {k: float(np.mean([s[k] for s in summaries])) for k in summaries[0]}


@dataclass
class Scored:
    """One model's test predictions reduced to its scores and to what pairing it with another
    model needs (its resampled MSEs and its MSE): evaluate keeps these and drops the
    predictions, so it holds one model's predictions at a time."""

    scores: dict
    boot_mse: np.ndarray  # (n_boot,): the MSE of each two-level resample
    mse: np.floating  # mean over replicates, as computed (float32 for float32 predictions)


def as_replicates(pred: np.ndarray) -> np.ndarray:
    """(R, N, A) from one model's predictions, (N, A) being one replicate."""
    pred = np.asarray(pred)
    return pred[None] if pred.ndim == 2 else pred


def _replicate_errors(pred, target, episodes):
    """(errors (R, N, A), per-episode sums of squared and absolute errors (R, E) each, counts
    (E,), the MSE as the mean over replicates, float32 for float32 predictions)."""
    errs = as_replicates(pred) - target
    sums = [_per_episode(err, episodes) for err in errs]
    mse = np.mean([(err ** 2).mean() for err in errs], dtype=errs.dtype)
    return errs, np.stack([s[0] for s in sums]), np.stack([s[1] for s in sums]), sums[0][2], mse




def _two_level(per_episode: np.ndarray, n: np.ndarray, draws: Draws) -> np.ndarray:
    """(n_boot,): ratio of per-episode sums (R, E) over counts (E,) on each resample."""
    return _over_drawn_replicates(_boot(per_episode, n, draws), draws)


def decision_scores(pred: np.ndarray, target: np.ndarray, episodes: np.ndarray, draws: Draws, ci: float) -> dict:
    """The gripper as a decision: accuracy and balanced accuracy (the mean of the open and closed
    recalls) of `pred >= GRIPPER_THRESHOLD` against the recorded command, raw units, (R, N)
    replicates of predictions, each score the mean over them, with two-level intervals."""
    uniq, inv = np.unique(episodes, return_inverse=True)
    truth = target >= GRIPPER_THRESHOLD

    def per_episode(mask_rows):
        return np.stack([np.bincount(inv, weights=m.astype(float), minlength=len(uniq)) for m in mask_rows])

    said = pred >= GRIPPER_THRESHOLD  # (R, N)
    correct = per_episode(said == truth)
    rows = np.bincount(inv, minlength=len(uniq)).astype(float)
    opened, closed = np.bincount(inv, weights=truth, minlength=len(uniq)), np.bincount(inv, weights=~truth, minlength=len(uniq))
    hit_open, hit_closed = per_episode(said & truth), per_episode(~said & ~truth)
    e = draws.episodes

    def recall(hits, count):  # (n_boot, R); a resample without that class gets 1 (nothing to miss)
        total = count[e].sum(-1)[:, None]
        return np.where(total > 0, hits[:, e].sum(-1).T / np.maximum(total, 1), 1.0)

    balanced_boot = _over_drawn_replicates(0.5 * (recall(hit_open, opened) + recall(hit_closed, closed)), draws)
    n_open, n_closed = int(truth.sum()), int((~truth).sum())
    rec_open = (said & truth).sum(1) / n_open if n_open else np.ones(len(said))
    rec_closed = (~said & ~truth).sum(1) / n_closed if n_closed else np.ones(len(said))
    return {"threshold": GRIPPER_THRESHOLD, "open_share": float(truth.mean()),
            "accuracy": float(np.mean(correct.sum(1) / rows.sum())),
            "accuracy_ci95": _interval(_two_level(correct, rows, draws), ci),
            "balanced_accuracy": float(np.mean(0.5 * (rec_open + rec_closed))),
            "balanced_accuracy_ci95": _interval(balanced_boot, ci)}


def score_errors(pred: np.ndarray, target: np.ndarray, episodes: np.ndarray, action_std: np.ndarray,
                 names: list[str], draws: Draws, ci: float, action_mean: np.ndarray | None = None) -> Scored:
    """pred ((R, N, A) replicates, or (N, A)) and target (N, A) on the standardised scale;
    raw-unit errors are err * action_std. Every score is the mean over the replicates. With
    `action_mean` and a `gripper` dimension: the motion dimensions' MSE on its own and the
    gripper scored as a decision (`decision_scores`) besides."""
    errs, se, ae, n, mse = _replicate_errors(pred, target, episodes)
    mse_boot = _boot(se, n, draws)
    boot = {"mse": _over_drawn_replicates(mse_boot, draws), "mae": _over_drawn_replicates(_boot(ae, n, draws), draws),
            "rmse": _over_drawn_replicates(np.sqrt(mse_boot), draws)}
    per_replicate = [_summary(err) for err in errs]
    out = _mean_of(per_replicate)
    out["ci95"] = {k: _interval(v, ci) for k, v in boot.items()}
    out["seeds"] = {"replicates": len(errs), "mse": [s["mse"] for s in per_replicate],
                    "mse_sd": float(np.std([s["mse"] for s in per_replicate], ddof=1)) if len(errs) > 1 else 0.0}
    out["raw"] = _mean_of([_summary(err * action_std) for err in errs])
    out["per_dimension"] = {
        name: {**_mean_of([_summary(err[:, i : i + 1]) for err in errs]),
               "raw": _mean_of([_summary(err[:, i : i + 1] * action_std[i]) for err in errs])}
        for i, name in enumerate(names)
    }
    if action_mean is not None and GRIPPER in names:
        g = names.index(GRIPPER)
        motion = [i for i in range(len(names)) if i != g]
        sums = [_per_episode(err[:, motion], episodes) for err in errs]
        motion_se, motion_n = np.stack([x[0] for x in sums]), sums[0][2]
        out["motion"] = {"dims": [names[i] for i in motion], "mse": float(np.mean([(err[:, motion] ** 2).mean() for err in errs])),
                         "ci95": _interval(_two_level(motion_se, motion_n, draws), ci)}
        raw = as_replicates(pred)[:, :, g] * action_std[g] + action_mean[g]
        out["gripper"] = decision_scores(raw, target[:, g] * action_std[g] + action_mean[g], episodes, draws, ci)
    return Scored(out, boot["mse"], mse)


# z(0.975) + z(0.80): a true difference this many standard errors from 0 is detected (two-sided,
# 5% level) with 80% probability
DETECTABLE_Z = 1.959964 + 0.841621  # two-sided 5% test (CI_LEVEL's), 80% power


def paired(a: Scored, b: Scored, draws: Draws, ci: float) -> dict:
    """MSE(a) - MSE(b) on the standardised scale (each the mean over its replicates), with a
    paired two-level bootstrap interval (the same episode and replicate draws for both).
    Negative means a is better; `a_better` is True when the whole interval is below 0.
    `detectable_80`: the smallest difference this run could detect with 80% power (2.8 times the
    difference's bootstrap standard error): a smaller true difference is likely to be missed."""
    diff = float(a.mse - b.mse)
    boot = a.boot_mse - b.boot_mse
    lo, hi = _interval(boot, ci)
    return {"mse_difference": diff, "ci95": [lo, hi], "a_better": bool(hi < 0), "b_better": bool(lo > 0),
            "detectable_80": float(DETECTABLE_Z * np.std(boot, ddof=1))}


def paired_difference(pred_a, pred_b, target, episodes, draws: Draws, ci) -> dict:
    """`paired` of two models' predictions ((R, N, A) or (N, A)) of the same rows."""
    def reduce(pred):
        _, se, _, n, mse = _replicate_errors(pred, target, episodes)
        return Scored({}, _over_drawn_replicates(_boot(se, n, draws), draws), mse)

    return paired(reduce(pred_a), reduce(pred_b), draws, ci)
