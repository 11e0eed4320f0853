"""Perceive, then act: can the frozen maps say where the named object is when they are taught
on many layouts, and does a policy that reads the frame but no true pose then manipulate?

Perception: the headline's frozen map trunk (`spatial.backbone`, `dmlram.features.maps`) on the
first frame of an episode (the hand at its home pose), and a small trainable head (two 3x3
convolutions, the second FiLM-ed by the instruction's MiniLM embedding, a 1x1 convolution to
keypoints, a spatial softmax, an MLP) regressing what the privileged control reads at the start
(`Scene.task_features`: the named object's position and turn, the place target). It is taught on
`--layouts` initial layouts of the scene, each rendered twice (each object named once), drawn
from sim indices no episode, DAgger round or fresh condition uses (LAYOUT_OFFSET...). The labels
come from the simulator (sim only), as in "learning by cheating"; the policy never reads them.

Action: the privileged control's head (bench/privileged_head.py's MLP) on the state window and the
task features, fitted on the demonstrations (and after `--rounds` DAgger rounds with true task
features, as privileged_head runs them). In the closed loop, from the `rollout.fresh_conditions`
fresh conditions, each episode's task features are the perception head's estimate from its
first frame and instruction: frames in, actions out, no true pose read. Beside it, the same
policy given the previous episode's instruction (of the 5 stepped together: the blind control;
McNemar's exact test on the paired conditions; the borrowed instruction mostly names an object
that is not in the scene), the instruction swap (the same initial states with the other object
named: `successes` counts lifts of the object now named), and the controller given the true
features. The perception errors are measured on the held-out layouts that also chose the best
epoch, so they are slightly optimistic; the closed loop's conditions are fresh.

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/perceive_then_act.py \\
        [--dataset sim_bridge] [--camera wrist] [--layouts 3000] [--rounds 3] [--json PATH]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from privileged_head import make_head  # noqa: E402
from repro import cpu_name, report  # noqa: E402

LAYOUT_OFFSET = 2_000_000  # above the fresh conditions' indices (FRESH_OFFSET + rollout.fresh_conditions)


def render_layouts(cfg, n: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(frames (2n, H, W, 3) uint8, task features (2n, 7), instructions): each of n layouts at its
    first step, with its named object and with the other one named (`swap`)."""
    from dmlram.core.parallel import parallel_map

    def chunk(start: int):
        from dmlram.data.contract import decode_image
        from dmlram.sources.scene import Scene
        from dmlram.sources.tasks import episode_rng

        scene = Scene.of(cfg)
        out = []
        try:
            for k in range(start, min(start + 100, n)):
                for swap in (False, True):
                    scene.start_episode(episode_rng(cfg.seed, LAYOUT_OFFSET + k), swap=swap)
                    out.append((decode_image(scene._image()), scene.task_features(), scene.instruction))
        finally:
            scene.close()
        return out

    rows = [r for part in parallel_map(chunk, list(range(0, n, 100))) for r in part]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows]), [r[2] for r in rows]


def make_net(channels: int, text_dim: int, out_dim: int, keypoints: int = 32, width: int = 64):
    import torch
    from torch import nn

    class PerceptionNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(channels, width, 3, padding=1)
            self.conv2 = nn.Conv2d(width, width, 3, padding=1)
            self.film = nn.Linear(text_dim, 2 * width)
            self.points = nn.Conv2d(width, keypoints, 1)
            self.mlp = nn.Sequential(nn.Linear(2 * keypoints + text_dim, 256), nn.ReLU(), nn.Linear(256, out_dim))

        def forward(self, maps, text):
            x = torch.relu(self.conv1(maps))
            scale, shift = self.film(text).chunk(2, dim=1)
            x = torch.relu(self.conv2(x) * (1 + scale[:, :, None, None]) + shift[:, :, None, None])
            logits = self.points(x)
            b, k, h, w = logits.shape
            p = torch.softmax(logits.flatten(2), dim=2).view(b, k, h, w)
            ys, xs = torch.linspace(-1, 1, h), torch.linspace(-1, 1, w)
            pts = torch.cat([(p.sum(3) * ys).sum(2), (p.sum(2) * xs).sum(2)], dim=1)
            return self.mlp(torch.cat([pts, text], dim=1))

    return PerceptionNet()


class Perception:
    """Maps of a frame and the instruction's embedding -> task features (raw units)."""

    def __init__(self, embedder, texts: dict, net, m_mean, m_std, t_mean, t_std):
        self.embedder, self.texts, self.net = embedder, texts, net
        self.m_mean, self.m_std, self.t_mean, self.t_std = m_mean, m_std, t_mean, t_std

    def inputs(self, maps: np.ndarray, instructions: list[str]):
        import torch

        x = (torch.from_numpy(np.asarray(maps, np.float32)) - self.m_mean) / self.m_std
        return x, torch.from_numpy(np.stack([self.texts[t] for t in instructions]))

    def estimate(self, rgbs, instructions: list[str]) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.net(*self.inputs(self.embedder.maps(np.stack(rgbs)), instructions)).numpy()
        return out * self.t_std + self.t_mean


def fit_perception(maps, tasks, instructions, texts, embedder, seed: int, epochs: int) -> tuple[Perception, dict]:
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n = len(maps)
    layout = np.arange(n) // 2  # both namings of a layout on one side of the split
    val = np.isin(layout, rng.choice(layout.max() + 1, (layout.max() + 1) // 10, replace=False))
    m = torch.from_numpy(maps[~val].astype(np.float32))
    m_mean, m_std = m.mean((0, 2, 3), keepdim=True), m.std((0, 2, 3), keepdim=True) + 1e-3
    t_mean, t_std = tasks[~val].mean(0), tasks[~val].std(0) + 1e-6
    net = make_net(maps.shape[1], len(next(iter(texts.values()))), tasks.shape[1])
    p = Perception(embedder, texts, net, m_mean, m_std, t_mean, t_std)
    x, t = p.inputs(maps, instructions)
    y = torch.from_numpy(((tasks - t_mean) / t_std).astype(np.float32))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    train_rows, val_rows = np.flatnonzero(~val), np.flatnonzero(val)
    best, best_state, curve = np.inf, None, []
    for _ in range(epochs):
        net.train()
        for b in np.array_split(rng.permutation(train_rows), max(1, len(train_rows) // 128)):
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(net(x[b], t[b]), y[b])
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            v = torch.nn.functional.mse_loss(net(x[val_rows], t[val_rows]), y[val_rows]).item()
        curve.append(round(v, 4))
        if v < best:
            best, best_state = v, {k: w.clone() for k, w in net.state_dict().items()}
    net.load_state_dict(best_state)
    net.eval()
    with torch.no_grad():
        est = net(x[val_rows], t[val_rows]).numpy() * t_std + t_mean
    err = np.linalg.norm(est[:, :2] - tasks[val_rows, :2], axis=1)
    target = np.linalg.norm(est[:, 5:7] - tasks[val_rows, 5:7], axis=1)
    mean_err = np.linalg.norm(tasks[val_rows, :2] - t_mean[:2], axis=1)
    return p, {"val_layouts": int(val.sum() // 2), "val_mse_by_epoch": curve,
               "named_object_xy_error_cm": {"median": round(100 * float(np.median(err)), 2),
                                            "mean": round(100 * float(err.mean()), 2),
                                            "within_2cm": round(float((err < 0.02).mean()), 3)},
               "train_mean_xy_error_cm": round(100 * float(mean_err.mean()), 2),
               "target_xy_error_cm": round(100 * float(target.mean()), 2)}


class PerceivedPolicy:
    """The privileged policy with each episode's task features estimated from its first frame
    and instruction (`Perception`); the true ones (`brief`) are not read."""

    needs_images = True

    def __init__(self, inner, perception: Perception, blind: bool = False):
        self.inner, self.perception, self.blind = inner, perception, blind
        self.embedder, self.visited = None, None

    def reset(self, episodes: int) -> None:
        self.inner.reset(episodes)
        self.known = [False] * episodes

    def record(self, episodes: int) -> None:
        self.inner.record(episodes)
        self.visited = self.inner.visited

    def instruct(self, instructions: list[str]) -> None:
        # blind: each episode given the previous one's instruction (of the episodes stepped together)
        self.instructions = list(np.roll(instructions, 1)) if self.blind else list(instructions)

    def brief(self, task) -> None:
        self.inner.brief(np.zeros_like(np.asarray(task, np.float32)))

    def __call__(self, which, rgbs, states):
        new = [j for j, i in enumerate(which) if not self.known[i]]
        if new:
            est = self.perception.estimate([rgbs[j] for j in new], [self.instructions[which[j]] for j in new])
            for j, e in zip(new, est):
                i = which[j]
                self.inner.task[i], self.known[i] = e, True
        return self.inner(which, rgbs, states)


def swapped(cfg, conditions, policy) -> list:
    """`policy`'s rollouts from `conditions` with the other object named (`run_lockstep`'s swaps)."""
    from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
    from dmlram.core.parallel import parallel_map

    def run(start: int):
        from dmlram.sources.lockstep import run_lockstep
        from dmlram.sources.scene import Scene
        from dmlram.sources.tasks import episode_rng

        mine = conditions[start:start + EPISODES_TOGETHER]
        scenes = [Scene.of(cfg) for _ in mine]
        try:
            policy.reset(len(mine))
            return run_lockstep(scenes, [episode_rng(c.seed, c.index) for c in mine], policy,
                                images=policy.needs_images, swaps=[True] * len(mine))
        finally:
            for scene in scenes:
                scene.close()

    return [r for part in parallel_map(run, list(range(0, len(conditions), EPISODES_TOGETHER))) for r in part]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="sim_bridge")
    ap.add_argument("--camera", default=None, help="the scene's camera for perception and the closed loop (default: the dataset's)")
    ap.add_argument("--layouts", type=int, default=3000)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3, help="DAgger rounds of the controller (true task features)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.analysis.rollout.dagger import dagger_rounds, privileged_learner, visit
    from dmlram.analysis.rollout.stats import mcnemar
    from dmlram.core.params import load_params
    from dmlram.features.maps import MapEmbedder
    from dmlram.features.text import TextEncoder
    from dmlram.sources.tasks import instruction_vocabulary

    params = load_params()
    d = args.dataset
    cfg = params.dataset(d)
    if args.camera:
        cfg = cfg.model_copy(update={"camera": args.camera})
    start = time.perf_counter()
    result = {"cpu": cpu_name(), "command": "PYTHONPATH=src python bench/perceive_then_act.py " + " ".join(sys.argv[1:]),
              "dataset": d, "camera": cfg.camera, "layouts": args.layouts}
    frames, tasks, instructions = render_layouts(cfg, args.layouts)
    result["render_s"] = round(time.perf_counter() - start, 1)
    embedder = MapEmbedder(params.spatial.backbone, params.image.weights_for(params.spatial.backbone), frames.shape[1:3], params.seed)
    t0 = time.perf_counter()
    maps = embedder.maps(frames)
    result["maps"] = {"layer": embedder.layer, "shape": list(embedder.shape), "seconds": round(time.perf_counter() - t0, 1)}
    encoder = TextEncoder(params.language.encoder, seed=params.seed)
    vocab = sorted(set(instructions) | set(instruction_vocabulary(cfg.scene)))  # every instruction the scene can give
    texts = dict(zip(vocab, encoder.embed(vocab)))
    fresh = fresh_conditions(cfg, params.rollout.fresh_conditions)
    learner = privileged_learner(d, params)
    learner.fit = lambda x, y: make_head("mlp", params).fit(x, y)
    learner.refit()
    t0 = time.perf_counter()
    perception, result["perception"] = fit_perception(maps, tasks, instructions, texts, embedder, params.seed, args.epochs)
    result["perception"]["fit_s"] = round(time.perf_counter() - t0, 1)
    print(d, "perception", result["perception"], flush=True)

    def closed_loop(label: str) -> None:
        _, truth = visit(cfg, fresh, learner.policy(), EPISODES_TOGETHER)
        _, seen = visit(cfg, fresh, PerceivedPolicy(learner.policy(), perception), EPISODES_TOGETHER)
        _, blind = visit(cfg, fresh, PerceivedPolicy(learner.policy(), perception, blind=True), EPISODES_TOGETHER)
        result.setdefault("closed_loop", {})[label] = {
            "true_task_features": int(sum(r.success for r in truth)), "perceived": int(sum(r.success for r in seen)),
            "perceived_blind": int(sum(r.success for r in blind)), "conditions": len(fresh),
            "perceived_swapped": int(sum(r.success for r in swapped(cfg, fresh, PerceivedPolicy(learner.policy(), perception)))),
            "perceived_vs_blind": mcnemar([{"source_id": c.source_id, "success": r.success} for c, r in zip(fresh, seen)],
                                          [{"source_id": c.source_id, "success": r.success} for c, r in zip(fresh, blind)])}
        print(d, label, result["closed_loop"][label], flush=True)

    closed_loop("0 rounds")
    if args.rounds:
        dagger_rounds(cfg, learner, rounds=args.rounds, conditions=params.dagger.conditions, beta=params.dagger.beta,
                      chunk=EPISODES_TOGETHER)
        closed_loop(f"{args.rounds} rounds")
    report(result, start, args.json)


if __name__ == "__main__":
    main()
