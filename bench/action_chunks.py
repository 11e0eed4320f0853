"""Do action chunks pay for this head? The privileged control's inputs (the state window and the
scene's task features, `dmlram.models.privileged`) on the demonstrations' train rows, fitted
with bench/privileged_head.py's `mlp` head to predict the next k actions of the demonstration
at once (ACT, Zhao et al. 2023), and rolled out from the `rollout.fresh_conditions` fresh
conditions with ACT's temporal ensembling: at each step the action played is the weighted mean
of every chunk so far that predicted this step, the oldest weighted exp(-m * 0), the next
exp(-m * 1), ... (`--ensemble m`; 0 is the plain mean). k = 1 is privileged_head's MLP itself.
The privileged inputs leave perception out: what is measured is what chunks give the head and
the demonstrations, before any DAgger round (the corrective expert labels one action per visited
state, not a chunk).

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/action_chunks.py \\
        [--datasets sim_bridge sim_kuka] [--chunks 1 4 8] [--ensemble 0.1] [--json PATH]

The last window of an episode has fewer than k steps after it: its chunk repeats the episode's
last action (the demonstration holds still at its end). The MLP's fit goes through the CPU's
BLAS, whose last bits can differ from one instruction set to another.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from privileged_head import make_head  # noqa: E402
from repro import cpu_name, report  # noqa: E402


def chunk_targets(episode: np.ndarray, step: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
    """(N, k * A): row i's action and the next k - 1 of its episode (rows of one episode in step
    order, as the window stage writes them), the episode's last action past its end."""
    out = np.empty((len(y), k, y.shape[1]), y.dtype)
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        if np.any(np.diff(step[rows]) != 1):
            raise SystemExit(f"episode {e}: its train rows are not consecutive steps")
        for j in range(k):
            out[rows, j] = y[rows[np.minimum(np.arange(len(rows)) + j, len(rows) - 1)]]
    return out.reshape(len(y), -1)


class ChunkedPolicy:
    """A privileged policy whose model predicts k standardised actions per row, played with
    temporal ensembling (module docstring); the rest is `PrivilegedPolicy`."""

    def __init__(self, inner, k: int, m: float):
        self.inner, self.k, self.m = inner, k, m
        self.needs_images, self.embedder, self.visited = False, None, None

    def reset(self, episodes: int) -> None:
        self.inner.reset(episodes)
        self.t = [0] * episodes
        self.chunks = [[] for _ in range(episodes)]  # (the step it was predicted at, (k, A) standardised)

    def record(self, episodes: int) -> None:
        self.inner.record(episodes)
        self.visited = self.inner.visited

    def brief(self, task) -> None:
        self.inner.brief(task)

    def __call__(self, which, rgbs, states):
        from dmlram.analysis.rollout.policies import to_command
        from dmlram.models.privileged import privileged_inputs
        from dmlram.models.state import predict_in_order

        inner = self.inner
        x = privileged_inputs(inner.states.state_inputs(states, which), inner.task[which])
        if self.visited is not None:
            for i, row in zip(which, x):
                self.visited[i].append(row)
        pred = predict_in_order(inner.model, x).reshape(len(which), self.k, -1)
        out = []
        for i, chunk in zip(which, pred):
            t = self.t[i]
            self.chunks[i] = [(s, c) for s, c in self.chunks[i] if t - s < self.k] + [(t, chunk)]
            votes = np.stack([c[t - s] for s, c in self.chunks[i]])  # oldest first
            w = np.exp(-self.m * np.arange(len(votes)))
            out.append(to_command(inner.states.to_raw((w[:, None] * votes).sum(0, keepdims=True) / w.sum())[0]))
            self.t[i] = t + 1
        return out


def successes(d: str, params, k: int, m: float) -> dict:
    from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.analysis.rollout.dagger import privileged_learner, visit
    from dmlram.core import layout
    from dmlram.data.windows import read_window_index

    learner = privileged_learner(d, params)
    index = read_window_index(layout.windows_dir(d))
    train = np.flatnonzero(index.mask("train"))
    x, y = learner.xs[0], learner.ys[0]
    if len(x) != len(train):
        raise SystemExit(f"{d}: {len(x)} demonstration rows for {len(train)} train rows (state.rf.max_rows subsampled them)")
    started = time.perf_counter()
    model = make_head("mlp", params).fit(x, chunk_targets(index.episode[train], index.step[train], y, k))
    fit_s = time.perf_counter() - started
    fresh = fresh_conditions(params.dataset(d), params.rollout.fresh_conditions)
    _, rollouts = visit(params.dataset(d), fresh, ChunkedPolicy(learner.make_policy(model), k, m), EPISODES_TOGETHER)
    n = int(sum(r.success for r in rollouts))
    print(f"{d} chunk {k}: {n} of {len(fresh)} (fit {fit_s:.0f} s)", flush=True)
    return {"successes": n, "conditions": len(fresh), "fit_s": round(fit_s, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["sim_bridge", "sim_kuka"])
    ap.add_argument("--chunks", nargs="+", type=int, default=[1, 4, 8])
    ap.add_argument("--ensemble", type=float, default=0.1, help="ACT's m: the weight of the i-th oldest chunk is exp(-m i)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from dmlram.core.params import load_params

    params = load_params()
    start = time.perf_counter()
    result = {"cpu": cpu_name(), "command": "PYTHONPATH=src python bench/action_chunks.py " + " ".join(sys.argv[1:]),
              "head": "mlp (bench/privileged_head.py), privileged inputs", "ensemble_m": args.ensemble,
              "by_chunk": {d: {str(k): successes(d, params, k, args.ensemble) for k in args.chunks} for d in args.datasets}}
    report(result, start, args.json)


if __name__ == "__main__":
    main()
