"""Running every policy from the same initial conditions and writing the stage's outputs."""

from __future__ import annotations

import logging
import time

from dmlram.analysis.rollout.conditions import FRESH_OFFSET, InitialCondition, fresh_conditions, held_out_episodes
from dmlram.analysis.rollout.figures import plot_rollouts
from dmlram.analysis.rollout.policies import EXPERT, POLICIES, SCRIPTED, Together
from dmlram.analysis.rollout.stats import check_scripted, mcnemar, summarize
from dmlram.core.atomic import write_json
from dmlram.core.errors import ContractError
from dmlram.core.figures import pyplot, save_figure
from dmlram.core.parallel import parallel_map
from dmlram.data.contract import GRIPPER_THRESHOLD

log = logging.getLogger(__name__)

FILM_POLICY = "headline"


# Episodes stepped together: a learned policy's backbone call per step batches this many frames
# per image policy, and memory holds (learned policies x this) PyBullet worlds of ~0.1 GB each
# (bench/scale.py measured rollout's peak PSS at 1.7 GiB for 2 test episodes, 4.9 GiB for 10).
# 5: the default's 20 test episodes and 40 fresh conditions are 4 and 8 chunks, whole rounds on
# 2 cores (with 30 fresh conditions, chunks of 4 left a core idle in two of seven rounds).
EPISODES_TOGETHER = 5


def run_rollouts(cfg, episodes: list[InitialCondition], policies: dict, *, film_policy: str = FILM_POLICY,
                 chunk: int = EPISODES_TOGETHER, workers: int | None = None):
    """Every policy from every episode's initial conditions, `chunk` episodes at a time (each
    (policy, episode) holds a PyBullet world, ~0.1 GB: memory stays bounded whatever the number
    of test episodes), the chunks in worker processes, one per core (`parallel_map`, one thread each;
    a chunk's results do not depend on where it runs). Returns ({policy: [per-episode result]},
    film, {"scripted"/"learned": seconds, summed over the chunks}), film being the frames and
    result of `film_policy`'s rollout of the first episode (None when that policy is not run)."""
    starts = list(range(0, len(episodes), chunk))
    parts = parallel_map(lambda start: _run_together(cfg, episodes[start:start + chunk], policies,
                                                 film_policy if start == 0 else None), starts, workers)
    results: dict = {name: [] for name in policies}
    seconds: dict = {}
    film = None
    for part, part_film, part_seconds in parts:
        for name, rows in part.items():
            results[name] += rows
        film = film or part_film  # the first episode's: later chunks keep no frames
        for key, value in part_seconds.items():
            seconds[key] = round(seconds.get(key, 0) + value, 2)
    return results, film, seconds


def _run_together(cfg, episodes: list[InitialCondition], policies: dict, film_policy: str):
    """`episodes` in one PyBullet world per (policy, episode): the scripted episodes together,
    the corrective expert's (every step its own label), then every other policy's together
    (`Together`, one backbone call per step)."""
    from dmlram.sources.lockstep import run_lockstep
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    n = len(episodes)
    learned = [name for name, policy in policies.items() if policy is not None and name != EXPERT]
    groups = [([name], None) for name in SCRIPTED if name in policies]
    if EXPERT in policies:
        groups.append(([EXPERT], policies[EXPERT]))
    if learned:
        groups.append((learned, Together([policies[name] for name in learned], n)))
    scenes = [Scene.of(cfg) for _ in range(n * max(1, len(learned)))]
    results: dict = {}
    seconds: dict = {}
    film = None
    try:
        for names, policy in groups:
            start = time.perf_counter()
            if policy is not None:
                policy.reset()
            expert = names == [EXPERT]
            worlds = scenes[:n * len(names)]
            keep = [names[j // n] == film_policy and j % n == 0 for j in range(len(worlds))]
            rollouts = run_lockstep(worlds, [episode_rng(episodes[j % n].seed, episodes[j % n].index)
                                             for j in range(len(worlds))], policy,
                                    images=[frames_for(policy, j // n) for j in range(len(worlds))], keep_frames=keep,
                                    swaps=[episodes[j % n].swap for j in range(len(worlds))],
                                    take=SCRIPTED.get(names[0], "named"), label=expert, expert_share=float(expert))
            for k, name in enumerate(names):
                results[name] = []
                for ep, r in zip(episodes, rollouts[k * n:(k + 1) * n]):
                    row = {"episode": ep.episode, "source_id": ep.source_id, "instruction": r.instruction, "success": r.success,
                           "outcome": r.outcome, "lift_m": r.lift_m, "other_lift_m": r.other_lift_m,
                           "closest_m": r.closest_m, "steps_to_success": r.steps_to_lift if r.success else None,
                           "final_distance_m": r.place_error_m, "steps": r.steps}
                    if name == "scripted" and ep.recorded_success is not None:
                        row["recorded_success"] = ep.recorded_success
                    results[name].append(row)
                if name == film_policy:
                    r, row = rollouts[k * n], results[name][0]
                    film = {"policy": name, "source_id": row["source_id"], "instruction": r.instruction, "frames": r.frames,
                            "success": r.success, "steps_to_success": row["steps_to_success"],
                            "final_distance_m": r.place_error_m}
            kind = "learned" if isinstance(policy, Together) else "scripted"  # the expert is a scripted reference too
            seconds[kind] = round(seconds.get(kind, 0) + time.perf_counter() - start, 2)
            log.info("%s: %s successes of %d in %.1f s", "+".join(names),
                     ", ".join(str(sum(r["success"] for r in results[name])) for name in names), n,
                     time.perf_counter() - start)
    finally:
        for scene in scenes:
            scene.close()
    return {name: results[name] for name in policies}, film, seconds


def frames_for(policy, k: int):
    """What `run_lockstep` renders for a world of policy k of a Together group: every frame, the
    first only (a policy that reads no other: FIRST_FRAME) or none."""
    from dmlram.sources.lockstep import FIRST_FRAME

    if not isinstance(policy, Together) or not policy.policies[k].needs_images:
        return False
    return FIRST_FRAME if getattr(policy.policies[k], "first_frame_only", False) else True


NOTES = {
    "scripted": "the scene's own scripted noisy policy (the reference)",
    "scripted_nearer": ("the scripted policy taking the object nearer the gripper, whatever the instruction says: what a "
                        "policy that ignores language gets by the layout alone"),
    "corrective_expert": ("the corrective expert that labels DAgger's states (sources/expert.py), every step its own "
                          "action re-planned from the state, without noise: the reference for what its labels can teach"),
    "privileged": ("PRIVILEGED control: a head on the state window (the scene's privileged.regressor, else the headline's "
                   "state regressor) given the true start pose of the named object and the place target (sim only), no "
                   "frames: what perception and grounding cost"),
    "privileged_dagger": ("PRIVILEGED control after the DAgger rounds (dagger@D): refitted on the states it visited, "
                          "labelled by the corrective expert"),
    "perceived": ("perceive, then act: the privileged control (after dagger@D's rounds where they ran, which used true "
                  "task features) acting on the named object's and the target's poses estimated from the episode's first "
                  "frame and instruction by the perception head (perceive@D, taught with the simulator's labels); no true "
                  "pose read"),
    "perceived_blind": "perceive, then act given another episode's instruction (the blind control)",
    "headline_language_blind": "the headline with language given another episode's instruction (the blind control)",
    "spatial": "the spatial variant: keypoints on the frozen backbone's mid-level maps, with the state",
    "spatial_language": "the spatial variant with FiLM from the instruction on its keypoint maps",
    "spatial_language_blind": "the spatial variant with language given another episode's instruction (the blind control)",
    "spatial_dagger": ("the spatial variant after the DAgger rounds (dagger_spatial@D): refitted with the frames and "
                       "states it visited, labelled by the corrective expert"),
    "spatial_language_dagger": ("the spatial variant with language after the DAgger rounds (dagger_spatial@D): refitted "
                                "with the frames and states it visited, labelled by the corrective expert"),
    "spatial_language_dagger_blind": ("the spatial variant with language after the DAgger rounds, given another "
                                      "episode's instruction (the blind control)"),
    "headline": "HeadlinePolicy: the fused image + state models",
    "image_only": "the headline's image head alone",
    "state_only": "the headline's state regressor alone",
    "mean_action": "the train-split mean action at every step (baseline)",
    "end_to_end": "the end-to-end baseline: a CNN over the frames and an MLP over the state, trained from pixels",
    "headline_language": "the headline's image and state models with the late fusion that also reads the instruction",
    "end_to_end_language": "the end-to-end baseline conditioned on the instruction (FiLM)",
}
# the McNemar pairs of each set: the headline against every other learned policy, and each
# language-conditioned policy against itself without language
PAIRS = {"headline": ("state_only", "image_only", "spatial", "end_to_end", "headline_language", "end_to_end_language"),
         "headline_language": ("headline_language_blind",),
         "spatial_language": ("spatial_language_blind", "spatial"),
         "end_to_end_language": ("end_to_end",),
         "privileged": ("headline",),
         "privileged_dagger": ("privileged",),
         "perceived": ("perceived_blind", "privileged_dagger", "privileged", "headline"),
         "spatial_dagger": ("spatial",),
         "spatial_language_dagger": ("spatial_language_dagger_blind", "spatial_language")}
SETS = {"test_episodes": "the initial conditions of the held-out test episodes (scripted: must reproduce fetch's "
                         "recorded outcome)",
        "fresh_conditions": "initial conditions no episode of any split used (sim episode indices from "
                            f"{FRESH_OFFSET}), the same for every policy",
        "fresh_swapped": "the fresh conditions' worlds with the other object named (the instruction swap): the "
                         "policies that read the instruction or the task"}
# the policies the instruction swap runs: the ones that can tell which object is named
SWAP_POLICIES = ("scripted", "privileged", "privileged_dagger", "perceived", "headline_language", "spatial_language", "end_to_end_language",
                 "spatial_language_dagger")


def summarize_set(dataset: str, cfg, results: dict) -> dict:
    """{policy: summary} of one set of initial conditions, with the headline's paired McNemar
    tests against state_only and image_only (the same conditions for every policy)."""
    out = {}
    for name, rows in results.items():
        out[name] = {"policy": NOTES[name], "max_steps": cfg.max_steps, **summarize(rows)}
        if name == "scripted":
            check_scripted(dataset, out[name])
        elif name not in SCRIPTED:
            out[name]["gripper"] = f"open (1) if predicted >= {GRIPPER_THRESHOLD} else closed (0)"
    for first, others in PAIRS.items():
        if first in results:
            out[first]["paired"] = {f"vs_{other}": mcnemar(results[first], results[other]) for other in others if other in results}
    return out


# rollout_baselines@D: none reads the image backbone
BASELINES = ("scripted", "corrective_expert", "mean_action", "state_only", "privileged")
DAGGER = "privileged_dagger"  # rollout_baselines@D too, where dagger@D ran its rounds
# rollout_baselines@D too, where perceive@D taught perception (its blind control where the instructions vary), in
# worlds rendered from the camera the perception head reads
PERCEIVED, PERCEIVED_BLIND = "perceived", "perceived_blind"
NEARER = "scripted_nearer"  # rollout_baselines@D too, where the scene has two objects (bridge)
BLIND = "headline_language_blind"  # rollout@D beside the headline with language
SPATIAL, SPATIAL_LANGUAGE = "spatial", "spatial_language"  # rollout@D too (the language twin where it was fitted)
SPATIAL_BLIND = "spatial_language_blind"
# rollout@D too, where dagger_spatial@D ran its rounds: of the language twin (with its blind control) where the
# instructions vary, else of the spatial variant
SPATIAL_DAGGER, SPATIAL_LANGUAGE_DAGGER = "spatial_dagger", "spatial_language_dagger"
SPATIAL_DAGGER_BLIND = "spatial_language_dagger_blind"
LEARNED = ("headline", "image_only")  # rollout@D, paired with the baselines' results
END_TO_END = "end_to_end"  # rollout@D too, where the end-to-end baseline was trained (end_to_end.enabled)
WITH_LANGUAGE = "headline_language"  # and where the language models were fitted (instructions that vary)
END_TO_END_LANGUAGE = "end_to_end_language"  # both: the end-to-end baseline conditioned on the instruction


def initial_conditions(cfg, raw_dir, windows_dir, fresh: int) -> dict:
    """{set: [InitialCondition]}: the test episodes' own starts, `fresh` fresh ones and, where
    the scene has two objects, the same fresh ones with the other object named."""
    from dataclasses import replace

    out = {"test_episodes": held_out_episodes(raw_dir, windows_dir, cfg), "fresh_conditions": fresh_conditions(cfg, fresh)}
    if cfg.scene == "bridge":
        out["fresh_swapped"] = [replace(c, swap=True) for c in out["fresh_conditions"]]
    return out


def run_sets(cfg, conditions: dict, policies: dict) -> tuple[dict, dict | None, dict]:
    """Every policy of `policies` from every set of initial conditions (the swapped set: those of
    SWAP_POLICIES): ({set: {policy: [per-episode result]}}, film, {set: seconds}). The sets run
    separately (each in chunks of its own), so the test episodes' results do not depend on how
    many fresh conditions there are."""
    rows, seconds, film = {}, {}, None
    for key, episodes in conditions.items():
        mine = {n: p for n, p in policies.items() if key != "fresh_swapped" or n in SWAP_POLICIES}
        if not episodes or not mine:
            continue
        rows[key], set_film, seconds[key] = run_rollouts(cfg, episodes, mine,
                                                         film_policy=FILM_POLICY if key == "test_episodes" else None)
        film = film or set_film
    return rows, film, seconds


def swap_followed(unswapped: list[dict], swapped: list[dict]) -> dict:
    """Per condition, what a policy lifted with each object named: whether the lifted object
    follows the instruction (the named one both times), stays the same object whichever is
    named (named once, the other once), or neither."""
    by_id = {r["source_id"]: r["outcome"] for r in unswapped}
    pairs = [(by_id[r["source_id"]], r["outcome"]) for r in swapped if r["source_id"] in by_id]
    follows = sum(a == b == "named" for a, b in pairs)
    same = sum({a, b} == {"named", "other"} for a, b in pairs)
    return {"conditions": len(pairs), "follows_instruction": follows, "same_object": same,
            "neither": len(pairs) - follows - same,
            "note": ("follows: the named object lifted both times; same_object: the same object lifted whichever was "
                     "named; neither: anything else (nothing lifted once or twice, or the other object both times)")}


def summarize_sets(dataset: str, cfg, rows: dict) -> dict:
    """{dataset: {"sets": ..., set: {policy: summary}}} from per-episode results of every policy,
    every policy's on the same initial conditions (`summarize_set` pairs them)."""
    order = [name for name in POLICIES if any(name in by_policy for by_policy in rows.values())]
    out = {key: summarize_set(dataset, cfg, {name: by_policy[name] for name in order if name in by_policy})
           for key, by_policy in rows.items()}
    for name, block in out.get("fresh_swapped", {}).items():
        if name in rows.get("fresh_conditions", {}):
            block["swap"] = swap_followed(rows["fresh_conditions"][name], rows["fresh_swapped"][name])
    return {dataset: {"sets": {key: SETS[key] for key in out}, **out}}


def same_conditions(baselines: dict, rows: dict) -> None:
    """The baselines' results must be of the same initial conditions as the learned policies'
    (a stale baselines file, e.g. after rollout.fresh_conditions changed outside DVC, would pair
    different episodes)."""
    for key, by_policy in rows.items():
        theirs = baselines.get(key)
        ours = [r["source_id"] for r in next(iter(by_policy.values()))]
        if theirs is None or any([r["source_id"] for r in v] != ours for v in theirs.values()):
            raise ContractError(f"the baseline rollouts ({key}) are of other initial conditions than this run's; "
                                "run `dvc repro` (rollout_baselines writes them)")


def write_rollouts(dataset: str, result: dict, film: dict | None, json_path, png_path) -> None:
    write_json(json_path, result)
    plot_rollouts(dataset, result[dataset], film, png_path)


def write_unavailable(dataset: str, source: str, json_path, png_path) -> None:
    """What a non-sim dataset gets: files that say why there are no rollouts."""
    reason = (f"{dataset} is a recorded ({source}) dataset: there is no simulator to close the loop in, "
              "so closed-loop rollouts are only available for sim datasets")
    write_json(json_path,
               {dataset: {"available": False, "reason": reason}})
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 1.4))
    ax.axis("off")
    ax.text(0.5, 0.5, f"{dataset}: closed-loop rollouts not available\n(recorded {source} data, no simulator)",
            ha="center", va="center", fontsize=10)
    save_figure(fig, png_path)
