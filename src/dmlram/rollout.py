"""Closed-loop rollouts (the `rollout@D` stage): do the predicted actions drive the arm to success?

The offline metrics score each prediction against the recorded action; here a policy's actions
*are* the control inputs. Every held-out TEST episode of a sim dataset is replayed from its own
initial conditions (fetch's episode `index`: the same object, target and camera poses and
per-episode factors, `dmlram.sources.sim.Scene.run_policy`) for the dataset's `max_steps`, with
the actions chosen by each policy, and scored by the scene's own rule (the object held more than
5 cm above its start at some step) plus the object's final distance to the place target:

  scripted     the scene's own noisy scripted policy: the reference, which must reproduce the
               recorded success of every episode (checked and reported)
  headline     `HeadlinePolicy` (models/<D>/headline) on the rendered frame and measured state
  image_only   the headline's image head alone (frames t-2..t), de-standardised with norm.json
  state_only   the headline's state regressor alone (states t-2..t and their differences)
  mean_action  the train-split mean action of norm.json at every step: a baseline

The learned policies' continuous dimensions are played as predicted; the gripper value is
thresholded to the scene's convention, open (1) when the prediction is >= 0.5 and closed (0)
below, 0.5 being half-way between the two commands the models were trained on. Models see the
frame as fetch records it (JPEG at quality 95, decoded), like their training data. Physics,
models and episode seeds are deterministic, so the same params give the same file.

Cost: every (policy, episode) has its own PyBullet world and all learned policies' episodes are
stepped together (`dmlram.sources.sim.run_lockstep`, `Together`), so that each control step
makes one backbone call for every new frame; only the image policies' worlds render. On a
2-core CPU a call's fixed cost dominates (a batch of 14 VGG16 frames costs less than 7 one at a
time), which brings a default-size dataset (7 test episodes, 40 steps, 224 px) to under a minute.

Writes `metrics/rollouts/<D>.json` ({D: {policy: {...}}}) and `plots/<D>/rollouts.png` (success
with 95% Wilson intervals per policy, and a filmstrip of one headline rollout). A non-sim
dataset has no simulator to close the loop in: both files then say that rollouts are not
available, so that a pipeline over mixed datasets still runs.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import layout
from .atomic import write_json
from .errors import ContractError
from .plots import pyplot, save_figure

log = logging.getLogger(__name__)

POLICIES = ("scripted", "headline", "image_only", "state_only", "mean_action")
GRIPPER_THRESHOLD = 0.5  # a predicted gripper value >= this opens (1), below it closes (0)
FILM_POLICY = "headline"
FILM_FRAMES = 6
Z95 = 1.959963984540054


# Episodes stepped together: a learned policy's backbone call per step batches this many frames
# per image policy, and memory holds (learned policies x this) PyBullet worlds of ~0.1 GB each
# (bench/scale.py measured rollout's peak PSS at 1.7 GiB for 2 test episodes, 4.9 GiB for 10).
EPISODES_TOGETHER = 4


def rollouts_path(dataset: str) -> Path:
    """Per dataset, so that a DVC matrix over datasets writes separate files."""
    return layout.METRICS / "rollouts" / f"{dataset}.json"


def rollouts_plot_path(dataset: str) -> Path:
    return layout.plots_dir(dataset) / "rollouts.png"


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion (95% by default); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"{successes} successes out of {n}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # exactly 0 (1) when none (all) succeeded, where rounding would leave a hair off
    return (0.0 if successes == 0 else max(0.0, centre - half)), (1.0 if successes == n else min(1.0, centre + half))


# --- which episodes ----------------------------------------------------------------------
@dataclass(frozen=True)
class HeldOutEpisode:
    episode: int  # the id in the raw and window parts (renumbered past dropped episodes)
    source_id: str  # f"{scene}-{seed}-{index}"
    index: int  # fetch's episode index: what seeds its initial conditions
    seed: int
    recorded_success: bool


def held_out_episodes(dataset: str, cfg) -> list[HeldOutEpisode]:
    """The dataset's held-out test episodes, mapped through meta.json's `source_id` to the sim
    episode index that seeded them; checks that the data were fetched with `cfg`'s scene and seed."""
    from .sources.sim import parse_source_id
    from .windows import read_window_columns

    meta_path = layout.raw_dir(dataset) / "meta.json"
    if not meta_path.is_file():
        raise ContractError(f"{meta_path}: not found; run `dvc repro` (the fetch stage writes it)")
    table = read_window_columns(layout.windows_dir(dataset), ["episode", "split"])
    episode, split = table["episode"].to_numpy(), table["split"].to_numpy(zero_copy_only=False)
    test = sorted({int(e) for e in episode[split == "test"]})
    meta = json.loads(meta_path.read_text())
    if meta.get("source") != "sim":
        raise ContractError(f"{meta_path}: {dataset} is not a sim dataset")
    if list(meta.get("image_shape", []))[:1] != [cfg.image_size]:
        raise ContractError(f"{meta_path}: images are {meta.get('image_shape')}, params say {cfg.image_size} px; "
                            "run `dvc repro`")
    info = {int(e["episode"]): e for e in meta["episode_info"]}
    out = []
    for e in test:
        if e not in info:
            raise ContractError(f"{meta_path}: no episode_info for test episode {e}; run `dvc repro`")
        scene, seed, index = parse_source_id(info[e]["source_id"])
        if (scene, seed) != (cfg.scene, cfg.seed):
            raise ContractError(f"{meta_path}: episode {e} is {info[e]['source_id']}, but params say scene "
                                f"{cfg.scene!r} and seed {cfg.seed}; run `dvc repro`")
        out.append(HeldOutEpisode(e, info[e]["source_id"], index, seed, bool(info[e]["success"])))
    if not out:
        raise ContractError(f"{layout.windows_dir(dataset)}: no test episodes")
    return out


# --- policies ----------------------------------------------------------------------------
def gripper_command(value: float) -> float:
    """The scene's gripper convention (1 open, 0 closed) from a continuous prediction."""
    return 1.0 if float(value) >= GRIPPER_THRESHOLD else 0.0


def to_command(raw: np.ndarray) -> np.ndarray:
    """A predicted raw action as played: continuous dimensions as predicted, gripper thresholded."""
    a = np.array(raw, dtype=np.float64).reshape(-1)
    a[6] = gripper_command(a[6])
    return a


class MeanActionPolicy:
    """The train-split mean action at every step."""

    needs_images = False
    embedder = None

    def __init__(self, norm: dict):
        self.action = to_command(np.asarray(norm["action_mean"]))

    def reset(self, episodes: int) -> None:
        pass

    def __call__(self, which: list[int], rgbs, states) -> list[np.ndarray]:
        return [self.action.copy() for _ in which]


class ModelPolicy:
    """The headline, or its image head or state regressor alone (a `dmlram.policy.HeadlinePolicy`
    of that kind), as a rollout policy over several episodes stepped together
    (`dmlram.sources.sim.run_lockstep`): its raw actions played as the scene's commands. Each
    step embeds all episodes' new frames in one backbone call (on a CPU a batch of a few frames
    costs about what one does); the kinds share one loaded set of models."""

    def __init__(self, policy):
        self.policy = policy
        self.needs_images = policy.needs_images
        self.embedder = policy.embedder if self.needs_images else None

    def reset(self, episodes: int) -> None:
        self.policy.reset(episodes)

    def predict(self, which: list[int], rgbs, states, embedded=None) -> np.ndarray:
        """(len(which), A) raw actions (`HeadlinePolicy.select_action`). `embedded`: the frames'
        embeddings when the caller has computed them (`Together`)."""
        return self.policy.select_action(rgbs, states, episodes=which, embedded=embedded)

    def __call__(self, which: list[int], rgbs, states, embedded=None) -> list[np.ndarray]:
        return [to_command(a) for a in self.predict(which, rgbs, states, embedded)]


class Together:
    """Several batched policies, `episodes` episodes each, as one policy over
    len(policies) * episodes worlds stepped together (world j: policy j // episodes, episode
    j % episodes), so that the backbone embeds every image policy's new frames in one call per
    step: on a small CPU the call's fixed cost dominates, and a batch of 14 frames can cost less
    than one of 7. (Batch composition can move bf16/fp32 rounding of an embedding; the run stays
    deterministic for a fixed set of policies and episodes.)"""

    def __init__(self, policies: list, episodes: int):
        embedders = {id(p.embedder) for p in policies if p.embedder is not None}
        if len(embedders) > 1:
            raise ValueError("policies stepped together must share one embedder")
        self.policies, self.n = policies, episodes
        self.embedder = next((p.embedder for p in policies if p.embedder is not None), None)
        self.needs_images = self.embedder is not None

    def reset(self, episodes: int | None = None) -> None:
        for policy in self.policies:
            policy.reset(self.n)

    def __call__(self, which: list[int], rgbs, states) -> list:
        from .policy import embed_frames

        imaged = [pos for pos, j in enumerate(which) if self.policies[j // self.n].needs_images]
        embedded = embed_frames(self.embedder, [rgbs[pos] for pos in imaged]) if imaged else None
        row_of = {pos: row for row, pos in enumerate(imaged)}
        out: list = [None] * len(which)
        for k, policy in enumerate(self.policies):
            mine = [pos for pos, j in enumerate(which) if j // self.n == k]
            if not mine:
                continue
            episodes = [which[pos] % self.n for pos in mine]
            kwargs = {}
            if policy.needs_images:
                kwargs["embedded"] = embedded[[row_of[pos] for pos in mine]]
            actions = policy(episodes, [rgbs[pos] for pos in mine], [states[pos] for pos in mine], **kwargs)
            for pos, action in zip(mine, actions):
                out[pos] = action
        return out


def load_policies(headline_dir, names=POLICIES) -> dict:
    """{name: policy} for the learned and baseline policies among `names` (`scripted` is None:
    the scene's own). A policy has `reset(episodes)`, `needs_images` and
    `(which, rgbs, states) -> [raw action]`, the batched form `run_lockstep` calls."""
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policies {unknown}; expected some of {POLICIES}")
    folder = Path(headline_dir)
    out: dict = {}
    loaded = None
    for name in names:
        if name == "scripted":
            out[name] = None
        elif name == "mean_action":
            norm = folder / "norm.json"
            if not norm.is_file():
                raise ContractError(f"{norm}: not found; run `dvc repro` (the export stage writes it)")
            out[name] = MeanActionPolicy(json.loads(norm.read_text()))
        else:
            if loaded is None:
                from .policy import HeadlinePolicy

                loaded = HeadlinePolicy.from_pretrained(folder)
            out[name] = ModelPolicy(loaded.view(name))
    return out


# --- running and scoring -----------------------------------------------------------------
def run_rollouts(cfg, episodes: list[HeldOutEpisode], policies: dict, *, film_policy: str = FILM_POLICY,
                 chunk: int = EPISODES_TOGETHER):
    """Every policy from every episode's initial conditions, `chunk` episodes at a time (each
    (policy, episode) holds a PyBullet world, ~0.1 GB: memory stays bounded whatever the number
    of test episodes). Returns ({policy: [per-episode result]}, film, {"scripted"/"learned":
    seconds}), film being the frames and result of `film_policy`'s rollout of the first episode
    (None when that policy is not run)."""
    results: dict = {name: [] for name in policies}
    seconds: dict = {}
    film = None
    for start in range(0, len(episodes), chunk):
        part, part_film, part_seconds = _run_together(cfg, episodes[start:start + chunk], policies,
                                                      film_policy if film is None else None)
        for name, rows in part.items():
            results[name] += rows
        film = film or part_film  # the first episode's: later chunks keep no frames
        for key, value in part_seconds.items():
            seconds[key] = round(seconds.get(key, 0) + value, 2)
    return results, film, seconds


def _run_together(cfg, episodes: list[HeldOutEpisode], policies: dict, film_policy: str):
    """`episodes` in one PyBullet world per (policy, episode): the scripted episodes together,
    then every other policy's together (`Together`, one backbone call per step)."""
    from .sources.sim import Scene, episode_rng, run_lockstep

    n = len(episodes)
    learned = [name for name, policy in policies.items() if policy is not None]
    groups = [(["scripted"], None)] if "scripted" in policies else []
    if learned:
        groups.append((learned, Together([policies[name] for name in learned], n)))
    scenes = [Scene(cfg.scene, cfg.image_size, cfg.max_steps, cfg.action_noise) for _ in range(n * max(1, len(learned)))]
    results: dict = {}
    seconds: dict = {}
    film = None
    try:
        for names, policy in groups:
            start = time.perf_counter()
            if policy is not None:
                policy.reset()
            worlds = scenes[:n * len(names)]
            keep = [names[j // n] == film_policy and j % n == 0 for j in range(len(worlds))]
            rollouts = run_lockstep(worlds, [episode_rng(episodes[j % n].seed, episodes[j % n].index)
                                             for j in range(len(worlds))], policy,
                                    images=[policy is not None and policy.policies[j // n].needs_images
                                            for j in range(len(worlds))], keep_frames=keep)
            for k, name in enumerate(names):
                results[name] = []
                for ep, r in zip(episodes, rollouts[k * n:(k + 1) * n]):
                    row = {"episode": ep.episode, "source_id": ep.source_id, "success": r.success,
                           "lift_m": r.lift_m, "steps_to_success": r.steps_to_lift if r.success else None,
                           "final_distance_m": r.place_error_m, "steps": r.steps}
                    if name == "scripted":
                        row["recorded_success"] = ep.recorded_success
                    results[name].append(row)
                if name == film_policy:
                    r, row = rollouts[k * n], results[name][0]
                    film = {"policy": name, "source_id": row["source_id"], "frames": r.frames,
                            "success": r.success, "steps_to_success": row["steps_to_success"],
                            "final_distance_m": r.place_error_m}
            seconds["scripted" if policy is None else "learned"] = round(time.perf_counter() - start, 2)
            log.info("%s: %s successes of %d in %.1f s", "+".join(names),
                     ", ".join(str(sum(r["success"] for r in results[name])) for name in names), n,
                     time.perf_counter() - start)
    finally:
        for scene in scenes:
            scene.close()
    return {name: results[name] for name in policies}, film, seconds


def summarize(rows: list[dict]) -> dict:
    """Success rate with its 95% Wilson interval, mean steps to success over the successful
    episodes, and the final object-to-target distance, over per-episode results."""
    n, k = len(rows), sum(r["success"] for r in rows)
    lo, hi = wilson_interval(k, n)
    steps = [r["steps_to_success"] for r in rows if r["success"] and r["steps_to_success"] is not None]
    dist = np.array([r["final_distance_m"] for r in rows], float)
    out = {
        "episodes": n, "successes": k, "success_rate": round(k / n, 4) if n else None,
        "success_ci95": [round(lo, 4), round(hi, 4)],
        "mean_steps_to_success": round(float(np.mean(steps)), 2) if steps else None,
        "final_distance_m": {"mean": round(float(dist.mean()), 4), "median": round(float(np.median(dist)), 4)}
        if n else None,
    }
    if rows and "recorded_success" in rows[0]:
        mismatch = [r["source_id"] for r in rows if r["success"] != r["recorded_success"]]
        out["recorded_successes"] = sum(r["recorded_success"] for r in rows)
        out["reproduces_recorded"] = not mismatch
        out["mismatches"] = mismatch
    out["per_episode"] = rows
    return out


def rollout_dataset(dataset: str, cfg, headline_dir=None, names=POLICIES) -> tuple[dict, dict | None, dict]:
    """The stage's computation for a sim dataset: ({dataset: {policy: summary}}, film, seconds)."""
    episodes = held_out_episodes(dataset, cfg)
    folder = Path(headline_dir) if headline_dir is not None else layout.headline_dir(dataset)
    policies = load_policies(folder, names)
    results, film, seconds = run_rollouts(cfg, episodes, policies)
    notes = {
        "scripted": "the scene's own scripted noisy policy (the reference)",
        "headline": "HeadlinePolicy: the fused image + state models",
        "image_only": "the headline's image head alone",
        "state_only": "the headline's state regressor alone",
        "mean_action": "the train-split mean action at every step (baseline)",
    }
    out = {}
    for name, rows in results.items():
        out[name] = {"policy": notes[name], "max_steps": cfg.max_steps, **summarize(rows)}
        if name == "scripted":
            check_scripted(dataset, out[name])
        else:
            out[name]["gripper"] = f"open (1) if predicted >= {GRIPPER_THRESHOLD} else closed (0)"
    if "headline" in results:  # the same initial conditions for every policy: paired
        out["headline"]["paired"] = {f"vs_{other}": mcnemar(results["headline"], results[other])
                                     for other in ("state_only", "image_only") if other in results}
    return {dataset: out}, film, seconds


def check_scripted(dataset: str, summary: dict) -> None:
    """The replayed scripted policy must reach fetch's recorded outcome on every episode: if it
    does not, the closed loop no longer replays the episodes (scene code, physics or seeds moved
    since fetch) and every learned policy's number would be measured in a different world."""
    if summary.get("reproduces_recorded", True):
        return
    raise ContractError(
        f"{dataset}: replaying the scripted policy does not reproduce fetch's recorded success on "
        f"{len(summary['mismatches'])} of {summary['episodes']} test episodes ({', '.join(summary['mismatches'][:5])}); "
        f"the simulation changed since fetch: re-fetch with `dvc repro --force fetch@{dataset}`, then `dvc repro`")


def mcnemar(a_rows: list[dict], b_rows: list[dict]) -> dict:
    """Success of two policies from the same initial conditions, paired: McNemar's exact test
    (two-sided binomial test on the discordant episodes: only a succeeded vs only b did)."""
    from scipy.stats import binomtest

    by_id = {r["source_id"]: r["success"] for r in b_rows}
    pairs = [(r["success"], by_id[r["source_id"]]) for r in a_rows if r["source_id"] in by_id]
    only_a = sum(a and not b for a, b in pairs)
    only_b = sum(b and not a for a, b in pairs)
    discordant = only_a + only_b
    p = binomtest(only_a, discordant, 0.5).pvalue if discordant else 1.0
    return {"episodes": len(pairs), "both": sum(a and b for a, b in pairs), "only_first": only_a,
            "only_second": only_b, "neither": sum(not a and not b for a, b in pairs),
            "success_difference": round((only_a - only_b) / len(pairs), 4) if pairs else None,
            "mcnemar_exact_p": round(float(p), 4)}


def write_rollouts(dataset: str, result: dict, film: dict | None, json_path=None, png_path=None) -> None:
    json_path = rollouts_path(dataset) if json_path is None else json_path
    png_path = rollouts_plot_path(dataset) if png_path is None else png_path
    write_json(json_path, result)
    plot_rollouts(dataset, result[dataset], film, png_path)


def write_unavailable(dataset: str, source: str, json_path=None, png_path=None) -> None:
    """What a non-sim dataset gets: files that say why there are no rollouts."""
    reason = (f"{dataset} is a recorded ({source}) dataset: there is no simulator to close the loop in, "
              "so closed-loop rollouts are only available for sim datasets")
    write_json(rollouts_path(dataset) if json_path is None else json_path,
               {dataset: {"available": False, "reason": reason}})
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 1.4))
    ax.axis("off")
    ax.text(0.5, 0.5, f"{dataset}: closed-loop rollouts not available\n(recorded {source} data, no simulator)",
            ha="center", va="center", fontsize=10)
    save_figure(fig, rollouts_plot_path(dataset) if png_path is None else png_path)


# --- figures -----------------------------------------------------------------------------


def plot_rollouts(dataset: str, summary: dict, film: dict | None, out_png, frames: int = FILM_FRAMES) -> None:
    """Success rate per policy with its 95% Wilson interval (bars), and a filmstrip of `frames`
    evenly spaced frames of one rollout (the headline's, when run)."""
    plt = pyplot()
    names = [n for n in POLICIES if n in summary] + [n for n in summary if n not in POLICIES]
    has_film = bool(film and film["frames"])
    fig = plt.figure(figsize=(1.7 * frames, 5.6 if has_film else 3.4))
    grid = fig.add_gridspec(2 if has_film else 1, frames, height_ratios=[1.6, 1] if has_film else [1], hspace=0.35)
    ax = fig.add_subplot(grid[0, :])
    rate = np.array([summary[n]["success_rate"] for n in names], float)
    lo = np.array([summary[n]["success_ci95"][0] for n in names], float)
    hi = np.array([summary[n]["success_ci95"][1] for n in names], float)
    colours = ["tab:gray" if n == "scripted" else "tab:red" if n == "headline" else "tab:blue" for n in names]
    x = np.arange(len(names))
    ax.bar(x, rate, color=colours, alpha=0.8)
    ax.errorbar(x, rate, yerr=[rate - lo, hi - rate], fmt="none", ecolor="black", capsize=4, lw=1)
    for xi, n in zip(x, names):
        s = summary[n]
        label = f"{s['successes']}/{s['episodes']}"
        if s.get("final_distance_m"):
            label += f"\n{100 * s['final_distance_m']['mean']:.1f} cm"
        ax.text(xi, 1.04, label, ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [n.replace("_", " ") for n in names], fontsize=8)
    ax.set_ylim(0, 1.22)
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_ylabel("success rate (95% Wilson)")
    steps = next(iter(summary.values())).get("max_steps", "?")
    ax.set_title(f"{dataset}: closed-loop success on {summary[names[0]]['episodes']} test episodes "
                 f"(lift > 5 cm within {steps} steps; labels: successes, mean final distance to target)",
                 fontsize=8)
    if has_film:
        shots = film["frames"]
        idx = np.linspace(0, len(shots) - 1, min(frames, len(shots))).round().astype(int)
        shots_axes = []
        for c in range(frames):
            a = fig.add_subplot(grid[1, c])
            shots_axes.append(a)
            a.axis("off")
            if c < len(idx):
                a.imshow(shots[idx[c]])
                a.set_title(f"t={idx[c]}", fontsize=7)
        outcome = "success" if film["success"] else "failure"
        if film["steps_to_success"]:
            outcome += f", lifted at step {film['steps_to_success']}"
        first, last = shots_axes[0].get_position(), shots_axes[-1].get_position()
        fig.text((first.x0 + last.x1) / 2, first.y0 - 0.02, f"{film['policy']} policy from the initial conditions "
                 f"of {film['source_id']}: {outcome}, final distance to target {100 * film['final_distance_m']:.1f} cm",
                 ha="center", va="top", fontsize=8)
    save_figure(fig, out_png)
