"""2. State groups: permutation importance of the headline state model (and, through it, of the
fusion CNN) over named groups of state dimensions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dmlram.analysis.explain.occlusion import fusion_predict
from dmlram.analysis.explain.rounding import sig6

REPEATS = 10  # permutations per state group


# (group, how a state name is recognised): the first rule that matches a name wins
GROUP_RULES: tuple[tuple[str, Callable[[str], bool]], ...] = (
    ("joint positions", lambda n: n.endswith(("_pos", "_position", "_positions", "_angle", "_q"))),
    ("joint velocities", lambda n: n.endswith(("_vel", "_velocity", "_velocities", "_dq"))),
    ("joint efforts", lambda n: n.endswith(("_effort", "_efforts", "_torque", "_torques"))),
    ("gripper", lambda n: n.startswith("gripper") or "gripper" in n),
    ("end-effector pose", lambda n: n.startswith(("ee_", "eef_", "tool_", "tcp_", "end_effector"))),
)


def state_groups(state_names: list[str]) -> dict[str, list[int]]:
    """Named groups of state dimensions (indices into `state_names`), in first-seen order.

    Names follow GROUP_RULES (`*_pos`, `*_vel`, `*_effort`, `gripper*`, `ee_*`/`tool_*`/...); a
    name no rule recognises is a group of its own, so any dataset's names give a valid grouping."""
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(state_names):
        lower = str(name).lower()
        label = next((g for g, rule in GROUP_RULES if rule(lower)), str(name))
        groups.setdefault(label, []).append(i)
    return groups


def group_columns(indices, n_states: int, history: int) -> np.ndarray:
    """Columns of `windows.state_features` that belong to these state dimensions: every lag in
    the window (column lag*S + s) and every step-to-step difference (H*S + lag*S + s)."""
    idx = np.asarray(indices, int)
    if idx.size and (idx.min() < 0 or idx.max() >= n_states):
        raise ValueError(f"state indices {idx.tolist()} outside 0..{n_states - 1}")
    lags = [lag * n_states + idx for lag in range(history)]
    diffs = [history * n_states + lag * n_states + idx for lag in range(history - 1)] if history > 1 else []
    return np.sort(np.concatenate(lags + diffs)).astype(int)


def _as_outputs(pred) -> dict[str, np.ndarray]:
    return pred if isinstance(pred, dict) else {"model": pred}


def _mse(pred: np.ndarray, y: np.ndarray) -> float:
    return float(((np.asarray(pred, np.float64) - y) ** 2).mean())


def group_permutation_importance(predict: Callable, x: np.ndarray, y: np.ndarray, groups: dict[str, np.ndarray],
                                 *, n_repeats: int = REPEATS, seed: int = 0) -> dict[str, dict]:
    """MSE increase when each group of columns of `x` is permuted (rows shuffled jointly).

    `predict(x)` returns an (N, A) array, or a dict of them (several outputs scored on the same
    permutations, e.g. the state model and the headline fusion); the result has one entry per output:
    {"baseline_mse", "groups": {name: {"mse_increase_mean", "mse_increase_std", "mse_increases"}}}.
    The protocol is scikit-learn's permutation_importance (see the module docstring)."""
    x = np.asarray(x)
    y = np.asarray(y, np.float64)
    base = {k: _mse(p, y) for k, p in _as_outputs(predict(x)).items()}
    group_seed = np.random.RandomState(seed).randint(np.iinfo(np.int32).max + 1)  # as sklearn: one for all
    increases: dict[str, dict[str, list[float]]] = {k: {} for k in base}
    for name, cols in groups.items():
        cols = np.asarray(cols, int)
        rng = np.random.RandomState(group_seed)
        permuted = x.copy()
        order = np.arange(len(x))
        for k in base:
            increases[k][name] = []
        for _ in range(n_repeats):
            rng.shuffle(order)
            permuted[:, cols] = permuted[order][:, cols]
            for k, p in _as_outputs(predict(permuted)).items():
                increases[k][name].append(_mse(p, y) - base[k])
    out = {}
    for k in base:
        out[k] = {"baseline_mse": base[k], "groups": {
            name: {"mse_increase_mean": float(np.mean(v)), "mse_increase_std": float(np.std(v)), "mse_increases": v}
            for name, v in increases[k].items()}}
    return out


def state_importance(state_model, fusion, windows, image_pred: np.ndarray, *, n_repeats: int = REPEATS,
                     seed: int = 0) -> dict:
    """Group permutation importance of the state model on the test rows, and through the fusion.
    `image_pred`: the image model's predictions of every row of `windows` (which may hold the
    test rows only, as the stage reads them)."""
    from dmlram.data.windows import state_features
    from dmlram.models.state import predict_in_order

    norm = windows.norm
    names = norm["state_names"]
    history = int(norm["state_history"])
    test = windows.mask("test")
    x = state_features(windows.state[test], history)
    groups = state_groups(names)
    columns = {g: group_columns(idx, len(names), history) for g, idx in groups.items()}
    image_test = image_pred[test]

    def predict(features):
        s = np.asarray(predict_in_order(state_model, features), np.float32).reshape(len(features), -1)
        return {"state_model": s, "headline": fusion_predict(fusion, image_test, s)}

    result = group_permutation_importance(predict, x, windows.target[test], columns, n_repeats=n_repeats, seed=seed)
    state = result["state_model"]
    ranked = sorted(groups, key=lambda g: -state["groups"][g]["mse_increase_mean"])
    summary = {}
    for g in ranked:
        summary[g] = {
            "states": [names[i] for i in groups[g]], "columns": int(len(columns[g])),
            "mse_increase_mean": sig6(state["groups"][g]["mse_increase_mean"]),
            "mse_increase_std": sig6(state["groups"][g]["mse_increase_std"]),
            "headline_mse_increase_mean": sig6(result["headline"]["groups"][g]["mse_increase_mean"]),
            "headline_mse_increase_std": sig6(result["headline"]["groups"][g]["mse_increase_std"]),
        }
    return {
        "protocol": ("sklearn.inspection.permutation_importance's, by hand for groups: all lags of a group's "
                     "states and their differences permuted together over the test rows; importance = MSE increase"),
        "n_repeats": n_repeats, "seed": seed, "rows": int(test.sum()),
        "baseline_mse": sig6(state["baseline_mse"]), "headline_baseline_mse": sig6(result["headline"]["baseline_mse"]),
        "ranking": ranked, "groups": summary,
    }
