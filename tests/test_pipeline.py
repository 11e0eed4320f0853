"""The DVC pipeline end to end, in a temporary git repository, on a tiny simulated dataset and
the real Bridge slice in tests/data (small images, random weights)."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from dmlram.data.windows import read_window_columns
from dmlram.features.inference import cpu_model

from conftest import BRIDGE_SLICE, ROOT, tiny_params

pytestmark = pytest.mark.slow
BIN = Path(sys.executable).parent


def run(cmd, cwd, check=True):
    env = {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}", "DVC_NO_ANALYTICS": "1"}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, shell=isinstance(cmd, str))
    if check and proc.returncode != 0:
        raise AssertionError(f"{cmd} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def sim_params() -> dict:
    p = tiny_params()
    p["image"]["compare"] = ["resnet", "vit"]
    # the end-to-end baseline on (off in the default), tiny
    p["end_to_end"].update({"enabled": True, "image_size": 16, "channels": [4, 4], "hidden": 8, "epochs": 3, "patience": 2})
    return p


def bridge_params() -> dict:
    """The real slice with the bundled ImageNet EfficientNet-Lite0 and its random twin (the ablation)."""
    p = tiny_params()
    p["datasets"] = ["bridge_debug"]
    p["image"].update({"compare": ["efficientnet", "efficientnet_random"], "backbone": "efficientnet",
                       "weights": "imagenet", "input_size": {"efficientnet": 64}})
    # the strategies the sim project does not already cover on real data: the control and language
    p["fusion"]["compare"] = ["late", "stack_state", "late_language"]
    p["spatial"]["backbone"] = "efficientnet"  # the maps of the bundled ImageNet Lite0, on the slice's own frames
    p["data"]["bridge_debug"] = {"source": "rlds", "path": str(BRIDGE_SLICE), "layout": "bridge_dataset",
                                 "splits": ["train"], "max_episodes": 25, "camera": "image_0",
                                 "image_size": None, "resize": "pad"}
    return p


def make_project(repo: Path, params: dict):
    for name in ("stages", "src", "reference"):
        shutil.copytree(ROOT / name, repo / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    shutil.copy(ROOT / "dvc.yaml", repo)
    shutil.copy(ROOT / "Makefile", repo)  # `make clean`, as README's way back to main after an experiment
    shutil.copy(ROOT / ".gitignore", repo)
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    run("git init -q && git config user.email t@t && git config user.name t", repo)
    run("dvc init -q && dvc config core.analytics false && git add -A && git commit -qm init", repo)
    first = run(["dvc", "repro"], repo)
    return repo, first


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """The tiny project after its first `dvc repro`, shared by the tests that leave it as they
    found it (they may re-run stages, but end with the same outputs and params)."""
    return make_project(tmp_path_factory.mktemp("project"), sim_params())


@pytest.fixture
def own_project(project, tmp_path):
    """A copy of the built project (git history, DVC cache and outputs) for a test that changes
    it, so that no other test depends on running before or after it."""
    repo, first = project
    copy = tmp_path / "project"
    shutil.copytree(repo, copy, symlinks=True)
    return copy, first


def test_the_full_pipeline_runs_on_the_real_bridge_slice(tmp_path):
    repo, _ = make_project(tmp_path, bridge_params())
    m = json.loads((repo / "metrics/metrics.json").read_text())["bridge_debug"]
    assert m["test"] == {"episodes": 5, "rows": 50}
    assert set(m["fusion"]) == {"efficientnet+rf", "efficientnet_random+rf"}
    assert m["weights"] == {"efficientnet": "imagenet", "efficientnet_random": "random"}
    assert set(m["pretraining"]["efficientnet"]) == {"image", "fusion with rf"}
    # the random twin: one initialisation per training replicate, each its own random weights
    twin = repo / "data/features/bridge_debug/efficientnet_random"
    assert sorted(p.name for p in twin.iterdir()) == ["init-0", "init-1"]
    assert (twin / "init-0/part-00000.parquet").read_bytes() != (twin / "init-1/part-00000.parquet").read_bytes()
    assert m["pretraining"]["efficientnet"]["image"]["random_initialisations"] == 2
    tables = (repo / "metrics/tables.md").read_text()
    assert "bridge_debug (mirrors the paper's bridge data)" in tables and "| efficientnet | " in tables
    assert "end_to_end" not in m and "Not run: end_to_end.enabled is false" in tables  # off: said, not an error
    assert "privileged" not in m and json.loads((repo / "data/privileged/bridge_debug/not_run.json").read_text())["reason"]
    assert set(m["spatial"]) == {"spatial", "spatial_language"}  # the spatial variant runs on recorded data too
    assert set(m["language"]) == {"late_language", "spatial_language"}  # fitted on the slice's four tasks
    assert m["language"]["late_language"]["minus_without"]["ci95"][0] <= m["language"]["late_language"]["minus_without"]["mse_difference"]
    assert "### Does pre-training help?" in tables
    assert (repo / "plots/bridge_debug/fig4_fusion_models.png").is_file()


def test_repro_writes_every_output(project):
    repo, first = project
    metrics = json.loads((repo / "metrics/metrics.json").read_text())
    for d in ("tiny",):
        m = metrics[d]
        assert set(m["image"]) == {"resnet", "vit"} and set(m["state"]) == {"rf"}
        assert set(m["fusion"]) == {"resnet+rf", "vit+rf"}
        assert set(m["baseline"]) == {"mean", "previous_action", "per_step_mean", "knn_state"}
        fused = m["fusion"]["resnet+rf"]
        assert fused["ci95"]["mse"][0] <= fused["mse"] <= fused["ci95"]["mse"][1]
        assert len(fused["per_dimension"]) == 7 and "raw" in fused
        assert m["weights"] == {"resnet": "random", "vit": "random"}
        # the privileged control beside them, with the headline minus it, and said to be privileged
        assert set(m["privileged"]) == {"privileged"} and m["headline"]["vs_privileged"]["model"] == "privileged"
        # the spatial variant and its language twin, each with its comparison
        assert set(m["spatial"]) == {"spatial", "spatial_language"} and m["headline"]["vs_spatial"]["model"] == "spatial"
        assert m["language"]["spatial_language"]["without"] == "spatial"
        assert "### The privileged control (sim only: not a competitor)" in (repo / "metrics/tables.md").read_text()
        for fig in ("fig2_image_models", "fig3_state_models", "fig4_fusion_models", "headline_pred_vs_actual"):
            assert (repo / "plots" / d / f"{fig}.png").stat().st_size > 1000
        assert (repo / "models" / d / "headline" / "headline.json").is_file()
        # curves: one dvclive custom plot per trained model, nothing else in its folder
        curves = sorted(str(f.relative_to(repo / "dvclive" / d)) for f in (repo / "dvclive" / d).rglob("*") if f.is_file())
        models = ["end_to_end/end_to_end", "end_to_end/end_to_end_language", "fusion/fusion-resnet+rf", "fusion/fusion-vit+rf",
                  "image/image-resnet", "image/image-vit", "spatial/spatial", "spatial/spatial_language"] + [
            f"strategies/resnet/{s}" for s in ("early", "hybrid", "stack_state", "late_language", "late_language_random",
                                               "early_language", "early_language_random")]  # the headline backbone's only
        assert curves == sorted(f"{m}/plots/custom/loss.json" for m in models)
        # the fusion strategies of the headline pair, each against late and the best single model
        assert set(m["strategies"]) == {"late", "early", "hybrid", "stack_state", "late_language", "late_language_random",
                                        "early_language", "early_language_random"}
        # what language buys (the tiny bridge scene names one of two objects): with minus without
        # the instruction, and the pre-trained minus the random-weight text encoder
        for name, without in (("late_language", "late"), ("early_language", "early")):
            lang = m["language"][name]
            assert lang["without"] == without and lang["minus_without"]["ci95"][0] <= lang["minus_without"]["mse_difference"]
            assert "minus_random_encoder" in lang
        assert "### What language buys" in (repo / "metrics/tables.md").read_text()
        assert (repo / "plots" / d / "fig6_language.png").stat().st_size > 1000
        # the stacking control: what the image adds beyond re-weighting the state model's prediction
        stacker = m["headline"]["vs_stacker"]
        assert stacker["model"] == "stack_state" and stacker["ci95"][0] <= stacker["mse_difference"] <= stacker["ci95"][1]
        tables = (repo / "metrics/tables.md").read_text()
        assert "headline minus stack_state" in tables
        # the end-to-end baseline from pixels, paired with the headline
        e2e = m["headline"]["vs_end_to_end"]
        assert e2e["model"] == "end_to_end" and e2e["ci95"][0] <= e2e["mse_difference"] <= e2e["ci95"][1]
        assert m["end_to_end"]["end_to_end"]["seeds"]["replicates"] == 2
        assert set(m["end_to_end"]) == {"end_to_end", "end_to_end_language"}  # the tiny bridge scene's instructions vary
        assert m["language"]["end_to_end_language"]["without"] == "end_to_end"
        assert "headline minus end_to_end" in tables and "| end to end: end_to_end |" in tables
        # the closed loop in tables.md too, each comparison with its power
        closed = tables.split("### The closed loop", 1)[1].split("###", 1)[0]
        assert "| fresh conditions | headline |" in closed and "power for the design effect" in closed
        assert m["strategy_comparison"]["late"]["vs_late"]["mse_difference"] == 0
        assert (repo / "plots" / d / "fig5_fusion_strategies.png").stat().st_size > 1000
    import pyarrow.parquet as pq

    windows = read_window_columns(repo / "data/windows/tiny", ["split", "fold"]).to_pandas()
    train = windows["split"] == "train"
    e2e = pq.read_table(repo / "data/end_to_end/tiny/end_to_end.parquet").to_pandas()  # one fit on train, no cross-fit
    assert sorted(e2e["replicate"].unique()) == [0, 1] and (e2e["produced_by_fold"] == -1).all()
    for path in ("data/image/tiny/image-resnet.parquet", "data/preds/tiny/state-rf.parquet",
                 "data/fusion/tiny/fusion-vit+rf.parquet", "data/strategies/tiny/resnet/early.parquet"):
        preds = pq.read_table(repo / path).to_pandas()
        # seeds: 2 training replicates, each predicting every row; every train prediction of
        # each, the fusion's inputs included, is out of fold
        assert sorted(preds["replicate"].unique()) == [0, 1], path
        by_replicate = [p.reset_index(drop=True) for _, p in preds.groupby("replicate")]
        for p in by_replicate:
            assert (p["row"] == windows.index).all()
            assert (p.loc[train, "produced_by_fold"] == windows.loc[train, "fold"]).all()
            assert (p.loc[~train, "produced_by_fold"] == -1).all()
        # the replicates are trained with other seeds: their predictions differ
        assert not np.allclose(np.stack(by_replicate[0]["pred"]), np.stack(by_replicate[1]["pred"])), path
    fused = metrics["tiny"]["fusion"]["resnet+rf"]
    assert fused["seeds"]["replicates"] == 2 and fused["seeds"]["mse_sd"] > 0
    assert np.isclose(np.mean(fused["seeds"]["mse"]), fused["mse"])
    assert metrics["tiny"]["baseline"]["mean"]["seeds"] == {"replicates": 1, "mse": [metrics["tiny"]["baseline"]["mean"]["mse"]],
                                                           "mse_sd": 0.0}
    summary = json.loads((repo / "metrics/summary.json").read_text())
    assert summary["headline"] == "resnet+rf" and summary["tiny"]["headline"]["mse"] == metrics["tiny"]["fusion"]["resnet+rf"]["mse"]
    assert summary["tiny"]["headline_vs_stack_state"]["mse_diff"] == metrics["tiny"]["headline"]["vs_stacker"]["mse_difference"]
    # hardware is an input: the summary, the tables and the figures' data name what embedded the frames
    assert summary["tiny"]["headline"]["embedded_with"] == metrics["tiny"]["precision"]["resnet"]
    assert summary["tiny"]["headline"]["embedded_with"].startswith(f"fp32 on {cpu_model()}")
    assert metrics["tiny"]["precision"]["vit"] in (repo / "metrics/tables.md").read_text()
    numbers = [v for v in pd.json_normalize(summary).iloc[0] if isinstance(v, float)]
    assert 10 <= len(numbers) <= 40  # compact: the full detail is metrics.json
    assert "vs_best_baseline" in metrics["tiny"]["headline"]
    for stage in ("fetch@tiny", "featurize@tiny-vit", "train_image@tiny", "fuse@tiny", "fuse_strategies@tiny", "evaluate", "export@tiny"):
        timing = json.loads((repo / "metrics/timing" / f"{stage}.json").read_text())
        assert 0 < timing["startup_s"] <= timing["total_s"], stage
    assert json.loads((repo / "metrics/timing/featurize@tiny-vit.json").read_text())["frames_per_s"] > 0
    tables = (repo / "metrics/tables.md").read_text()
    assert "does not state its" in tables and "Table II" in tables and "Table V" not in tables
    assert "tiny" in json.loads((repo / "metrics/metrics.json").read_text())
    assert (repo / "dvc.lock").is_file()


def test_second_repro_does_nothing(project):
    repo, _ = project
    again = run(["dvc", "repro"], repo)
    assert "Running stage" not in again.stdout


def set_params(repo, **params) -> str:
    original = (repo / "params.yaml").read_text()
    p = yaml.safe_load(original)
    for key, value in params.items():
        node = p
        *path, last = key.split(".")
        for part in path:
            node = node[part]
        node[last] = value
    (repo / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))
    return original


def stages_run(output: str) -> set[str]:
    return {line.split("'")[1] for line in output.splitlines() if line.startswith("Running stage")}


def stages_redone(output: str) -> set[str]:
    """The stages DVC ran or restored from its run-cache: whether a stage whose deps changed is
    run or restored depends on what an earlier test happened to run (the queued sweep runs
    image.backbone=vit too), so a test of what a change touches counts both."""
    return stages_run(output) | {line.split("'")[1] for line in output.splitlines() if "is cached - skipping run" in line}


def repro_with(repo, **params) -> tuple[set[str], str]:
    """Set params in the project's params.yaml and `dvc repro`: (the stages that ran, `dvc metrics diff`)."""
    set_params(repo, **params)
    ran = stages_run(run(["dvc", "repro"], repo).stdout)
    return ran, run(["dvc", "metrics", "diff"], repo).stdout


def test_dvc_metrics_and_plots_commands_work(project):
    repo, _ = project
    shown = json.loads(run(["dvc", "metrics", "show", "--json"], repo).stdout)
    files = next(iter(shown.values()))["data"]  # keyed by revision ("" = the workspace)
    assert set(files) == {"metrics/summary.json"}  # metrics.json is an ordinary output, not a metric
    table = run("COLUMNS=120 dvc exp show", repo).stdout
    mse = files["metrics/summary.json"]["data"]["tiny"]["headline"]["mse"]
    row = next(line for line in table.splitlines() if line.strip().startswith("workspace"))
    shown_numbers = [float(x) for x in re.findall(r"-?\d+\.\d+", row)]
    assert "tiny.headline.mse" in table and "…" not in table
    assert any(abs(x - mse) < 1e-3 * abs(mse) for x in shown_numbers), row
    plots = run(["dvc", "plots", "show"], repo)
    assert "WARNING" not in plots.stdout + plots.stderr and "error" not in (plots.stdout + plots.stderr).lower()
    charts = json.loads(run(["dvc", "plots", "show", "--json"], repo).stdout)["data"]
    curves = {k: v for k, v in charts.items() if k.startswith("dvclive/")}
    # one chart per model, train and val loss together: 4 late-pipeline, the headline's 7 strategies (3, and the
    # two language ones with each text encoder), the end-to-end baseline and the spatial variant, each with its
    # language-conditioned twin
    assert len(curves) == 15
    for chart in curves.values():
        fields = {row["field"] for row in chart[0]["content"]["data"]["values"]}
        assert fields == {"train_loss", "val_loss"}


def test_exported_headline_predicts_what_the_pipeline_predicted(project):
    repo, _ = project

    from dmlram.data.contract import decode_image, read_steps
    from dmlram.data.preds import read_preds
    from dmlram.data.windows import read_windows
    from dmlram.deploy.predictor import HeadlinePredictor

    cwd = os.getcwd()
    os.chdir(repo)
    try:
        windows = read_windows("data/windows/tiny")
        preds = read_preds("data/fusion/tiny/fusion-resnet+rf.parquet", windows, replicate=0)[0]  # the exported one
        steps, _ = read_steps("data/raw/tiny", columns=["episode", "image", "state"])
        policy = HeadlinePredictor.load("models/tiny/headline")
        start = int(np.flatnonzero((windows.split == "test") & (windows.step == 0))[0])
        images, states = steps["image"].to_pylist(), steps["state"].to_pylist()
        for row in range(start, start + 4):
            observation = {"image": decode_image(images[row]), "state": np.array(states[row])}
            action = policy.step(observation) if row % 2 else policy.step(observation["image"], observation["state"])
            assert np.allclose(action, windows.to_raw(preds[row]), rtol=1e-3, atol=1e-4), row
        from dmlram.core.errors import ContractError

        frame = decode_image(images[start])
        with pytest.raises(ContractError, match="want uint8 0-255"):  # a float frame in [0, 1], never cast to black
            policy.step(frame.astype(np.float32) / 255, np.array(states[start]))
        with pytest.raises(ContractError, match="channels first"):
            policy.step(frame.transpose(2, 0, 1).copy(), np.array(states[start]))
        with pytest.raises(ContractError, match=r"state 0: got shape \(3,\)"):
            policy.step(frame, np.zeros(3))
        # a file changed after export is refused by its hash, before any model is built
        copy = Path(repo) / "models/tiny/headline-copy"
        shutil.copytree("models/tiny/headline", copy)
        (copy / "norm.json").write_text((copy / "norm.json").read_text().replace("\n", " \n", 1))
        with pytest.raises(ContractError, match="sha256 is not the one"):
            HeadlinePredictor.load(copy)
        shutil.rmtree(copy)
    finally:
        os.chdir(cwd)


def test_a_policy_folder_round_trips_bit_for_bit_and_holds_no_pickle(project, tmp_path):
    """LeRobot's pair: from_pretrained, save_pretrained, from_pretrained again gives the same
    actions bit for bit; the files are safetensors and skops, and an older format is refused."""
    from dmlram.core.errors import ContractError
    from dmlram.data.contract import decode_image, read_steps
    from dmlram.deploy.folder import MANIFEST
    from dmlram.deploy.policy import HeadlinePolicy

    repo, _ = project
    folder = repo / "models/tiny/headline"
    assert sorted(p.suffix for p in folder.iterdir()) == [".json", ".json", ".safetensors", ".safetensors", ".skops"]
    steps, _ = read_steps(repo / "data/raw/tiny", columns=["image", "state"])
    rgbs = [decode_image(b) for b in steps["image"].to_pylist()[:6]]
    states = np.array(steps["state"].to_pylist()[:6])

    def actions(policy):
        policy.reset(episodes=2)
        return [policy.select_action(rgbs[t:t + 2], states[t:t + 2]) for t in range(0, 6, 2)]

    first = HeadlinePolicy.from_pretrained(folder)
    first.save_pretrained(tmp_path / "again")
    second = HeadlinePolicy.from_pretrained(tmp_path / "again")
    assert all(np.array_equal(a, b) for a, b in zip(actions(first), actions(second)))
    manifest = json.loads((tmp_path / "again" / MANIFEST).read_text())
    manifest.pop("format_version")  # as the pickled folders of format 1 were
    (tmp_path / "again" / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ContractError, match="format 1.*re-export"):
        HeadlinePolicy.from_pretrained(tmp_path / "again")


def test_the_rollout_stage_runs_the_headline_and_writes_metrics_and_figure(project):
    repo, _ = project
    result = json.loads((repo / "metrics/rollouts/tiny.json").read_text())["tiny"]
    # the bridge scene's two objects: the fresh conditions again with the other object named
    assert set(result["sets"]) == {"test_episodes", "fresh_conditions", "fresh_swapped"}
    out = result["test_episodes"]
    windows = read_window_columns(repo / "data/windows/tiny", ["episode", "split"]).to_pandas()
    test_eps = sorted(windows.loc[windows["split"] == "test", "episode"].unique())
    meta = json.loads((repo / "data/raw/tiny/meta.json").read_text())
    recorded = {e["source_id"]: e["success"] for e in meta["episode_info"] if e["episode"] in test_eps}
    assert set(out) == {"scripted", "scripted_nearer", "corrective_expert", "privileged", "privileged_dagger", "headline", "image_only",
                        "state_only", "mean_action",
                        "spatial", "end_to_end", "headline_language", "headline_language_blind", "spatial_language",
                        "spatial_language_blind", "end_to_end_language", "spatial_language_dagger",
                        "spatial_language_dagger_blind", "perceived", "perceived_blind"}
    assert set(out["spatial_language"]["paired"]) == {"vs_spatial_language_blind", "vs_spatial"}
    # after its DAgger rounds, against its blind control and against itself before them
    assert set(out["spatial_language_dagger"]["paired"]) == {"vs_spatial_language_dagger_blind", "vs_spatial_language"}
    assert set(out["end_to_end_language"]["paired"]) == {"vs_end_to_end"}  # with minus without language, paired
    assert set(out["headline_language"]["paired"]) == {"vs_headline_language_blind"}  # and against its blind control
    assert set(out["privileged"]["paired"]) == {"vs_headline"}
    assert set(out["privileged_dagger"]["paired"]) == {"vs_privileged"}  # after the DAgger rounds minus before
    # perceive, then act: against its blind control, the controller given the true poses, the headline
    assert set(out["perceived"]["paired"]) == {"vs_perceived_blind", "vs_privileged_dagger", "vs_privileged", "vs_headline"}
    # the grounding evaluation: which object each rollout lifted, and how near the fingers came to each
    for name, block in out.items():
        assert sum(block["outcomes"].values()) == block["episodes"] and block["outcomes"]["named"] == block["successes"]
        assert all(len(r["closest_m"]) == 2 and len(r["other_lift_m"]) == 1 for r in block["per_episode"]), name
    swapped = result["fresh_swapped"]
    assert set(swapped) == {"scripted", "privileged", "privileged_dagger", "perceived", "headline_language", "spatial_language",
                            "end_to_end_language", "spatial_language_dagger"}
    assert all(block["swap"]["conditions"] == len(block["per_episode"]) for block in swapped.values())
    flipped = {r["source_id"]: r["instruction"] for r in swapped["scripted"]["per_episode"]}
    assert all(flipped[r["source_id"]] != r["instruction"] for r in result["fresh_conditions"]["scripted"]["per_episode"])
    # each episode's instruction, the one the scene named (and the language policy was given)
    assert all(r["instruction"] for r in out["headline_language"]["per_episode"])
    said = [r["instruction"] for r in out["scripted"]["per_episode"]]
    assert [r["instruction"] for r in out["headline_language"]["per_episode"]] == said
    for name, block in out.items():
        assert block["episodes"] == len(test_eps) and len(block["per_episode"]) == len(test_eps), name
        assert {r["source_id"] for r in block["per_episode"]} == set(recorded), name
        lo, hi = block["success_ci95"]
        assert 0 <= lo <= block["success_rate"] <= hi <= 1, name
        assert all(r["steps"] <= 12 for r in block["per_episode"])  # the dataset's max_steps
    assert out["scripted"]["reproduces_recorded"]
    assert {r["source_id"]: r["success"] for r in out["scripted"]["per_episode"]} == recorded
    assert all(r["steps"] == 12 for r in out["headline"]["per_episode"])  # a learned policy plays the budget
    paired = out["headline"]["paired"]  # McNemar on the same initial conditions
    assert set(paired) == {"vs_state_only", "vs_image_only", "vs_spatial", "vs_end_to_end", "vs_headline_language",
                           "vs_end_to_end_language"}
    assert all(c["episodes"] == len(test_eps) for c in paired.values())
    # fresh conditions: rollout.fresh_conditions of them, none a fetched episode's, the same for every policy
    fresh = result["fresh_conditions"]
    n_fresh = yaml.safe_load((repo / "params.yaml").read_text())["rollout"]["fresh_conditions"]
    ids = [r["source_id"] for r in fresh["scripted"]["per_episode"]]
    assert len(ids) == n_fresh > 0 and not set(ids) & {e["source_id"] for e in meta["episode_info"]}
    assert all([r["source_id"] for r in block["per_episode"]] == ids for block in fresh.values())
    assert "reproduces_recorded" not in fresh["scripted"]
    assert set(fresh["headline"]["paired"]) == {"vs_state_only", "vs_image_only", "vs_spatial", "vs_end_to_end",
                                                "vs_headline_language", "vs_end_to_end_language"}
    assert (repo / "plots/tiny/rollouts.png").stat().st_size > 5000
    # the baselines (scripted, mean action, state model alone) in a stage of their own, which a
    # headline backbone change leaves alone
    for stage, kinds in (("rollout_baselines@tiny", {"scripted", "learned"}), ("rollout@tiny", {"learned"})):
        timing = json.loads((repo / f"metrics/timing/{stage}.json").read_text())
        # the perceived policies' worlds, rendered from their own camera, are sets of their own
        assert all(set(seconds) == ({"learned"} if key.endswith("_perceived") else kinds)
                   for key, seconds in timing["rollout_s"].items()), stage
        assert timing["episodes"] == {"test_episodes": len(test_eps), "fresh_conditions": n_fresh,
                                      "fresh_swapped": n_fresh}, stage
    baselines = json.loads((repo / "data/rollouts/tiny/baselines.json").read_text())
    assert set(baselines["test_episodes"]) == {"scripted", "scripted_nearer", "corrective_expert", "mean_action",
                                               "state_only", "privileged", "privileged_dagger", "perceived",
                                               "perceived_blind"}
    # the perception head behind them: taught on the rendered layouts, both namings of each, read
    # from the wrist camera (perception.camera for the bridge scene)
    perception = json.loads((repo / "data/perception/tiny/perception.json").read_text())
    assert perception["camera"] == "wrist" and perception["maps"]["backbone"] == "resnet"
    assert perception["report"]["layouts"] == 6 and perception["report"]["rows"] == 12
    assert perception["text_encoder"]["encoder"] == "minilm"
    # the DAgger rounds behind privileged_dagger: the expert's own states, then a mixture with the
    # learner's, each round on conditions of its own, every step of every episode labelled
    dagger = json.loads((repo / "data/dagger/tiny/dagger.json").read_text())
    hp = yaml.safe_load((repo / "params.yaml").read_text())["dagger"]
    # on the bridge scene the privileged control's head is the MLP (privileged.regressor), fitted and refitted
    from dmlram.data.preds import read_preds_info

    assert dagger["head"] == "mlp" == read_preds_info(repo / "data/privileged/tiny/privileged.parquet")["regressor"]
    assert [r["expert_share"] for r in dagger["rounds"]] == [hp["beta"] ** r for r in range(hp["rounds"])]
    assert all(r["rows_added"] == hp["conditions"] * 12 for r in dagger["rounds"])  # the learner plays the budget
    assert dagger["rounds"][-1]["rows_fitted"] == dagger["demonstration_rows"] + hp["rounds"] * hp["conditions"] * 12
    # and behind spatial_language_dagger: each visited step a window of its own, fitted beside the train episodes
    spatial = json.loads((repo / "data/dagger_spatial/tiny/dagger.json").read_text())
    assert spatial["model"] == "spatial_language_dagger" and spatial["from"] == "spatial_language"
    assert [r["expert_share"] for r in spatial["rounds"]] == [hp["beta"] ** r for r in range(hp["rounds"])]
    assert [r["rows_fitted"] for r in spatial["rounds"]] == [
        spatial["demonstration_rows"] + r * hp["conditions"] * 12 for r in range(1, hp["rounds"] + 1)]
    assert baselines["test_episodes"]["state_only"] == out["state_only"]["per_episode"]


def test_batched_policies_predict_what_the_headline_predictor_does(project, monkeypatch):
    """Episodes stepped together, and policies sharing one backbone call, give what
    HeadlinePredictor.step gives one episode at a time."""

    from dmlram.analysis.rollout.policies import ModelPolicy, Together, load_policies
    from dmlram.data.contract import decode_image, read_steps
    from dmlram.deploy.predictor import HeadlinePredictor

    monkeypatch.chdir(project[0])
    steps, _ = read_steps("data/raw/tiny", columns=["episode", "image", "state"])
    episode = steps["episode"].to_numpy()
    images, states = steps["image"].to_pylist(), steps["state"].to_pylist()
    starts = [int(np.flatnonzero(episode == e)[0]) for e in (0, 1)]
    single = [HeadlinePredictor.load("models/tiny/headline") for _ in starts]
    policies = load_policies("models/tiny/headline", ("headline", "image_only", "state_only"))
    together = Together([policies[n] for n in ("headline", "image_only", "state_only")], 2)
    together.reset()
    alone = ModelPolicy(policies["headline"].policy.view("headline"))  # its own histories, the same models
    alone.reset(2)
    for t in range(4):
        rgbs = [decode_image(images[s + t]) for s in starts]
        obs = [np.array(states[s + t]) for s in starts]
        want = np.stack([p.step(rgb, st) for p, rgb, st in zip(single, rgbs, obs)])
        assert np.allclose(alone.predict([0, 1], rgbs, obs), want, rtol=1e-3, atol=1e-4), t
        # worlds 0-1: headline, 2-3: image only, 4-5: state only; world 2 stopped, say
        got = together([0, 1, 3, 4, 5], rgbs + [rgbs[1]] + rgbs, obs + [obs[1]] + obs)
        assert np.allclose(np.stack(got[:2])[:, :6], want[:, :6], rtol=1e-3, atol=1e-4), t
        assert [a[6] for a in got[:2]] == [1.0 if g >= 0.5 else 0.0 for g in want[:, 6]]


def test_the_end_to_end_policy_in_the_closed_loop_predicts_what_training_predicted(project, monkeypatch):
    """Stepping the saved end-to-end model over a test episode's recorded frames and states (its
    own frame and state histories) gives replicate 0's predictions of those rows."""
    from dmlram.data.contract import decode_image, read_steps
    from dmlram.data.preds import read_preds
    from dmlram.data.windows import read_windows
    from dmlram.models.end_to_end import EndToEndPolicy

    monkeypatch.chdir(project[0])
    windows = read_windows("data/windows/tiny")
    steps, _ = read_steps("data/raw/tiny", columns=["episode", "image", "state", "instruction"])
    start = int(np.flatnonzero((windows.split == "test") & (windows.step == 0))[0])
    images, states = steps["image"].to_pylist(), steps["state"].to_pylist()
    for name in ("end_to_end", "end_to_end_language"):  # the language one embeds the episode's instruction itself
        preds = read_preds(f"data/end_to_end/tiny/{name}.parquet", windows, replicate=0)[0]
        policy = EndToEndPolicy.from_files(f"data/end_to_end/tiny/{name}.safetensors", windows.norm)
        policy.reset(1)
        policy.instruct([steps["instruction"][int(windows.frame_rows[start, -1])].as_py()])
        for row in range(start, start + 4):
            action = policy.select_action([decode_image(images[row])], [np.array(states[row])])[0]
            assert np.allclose(action, windows.to_raw(preds[row]), rtol=1e-4, atol=1e-5), (name, row)


def test_rolling_out_again_gives_the_same_bytes_and_dvc_sees_nothing_to_do(project):
    repo, _ = project
    before = (repo / "metrics/rollouts/tiny.json").read_bytes()
    ran = stages_run(run(["dvc", "repro", "--force", "--single-item", "rollout@tiny"], repo).stdout)
    assert ran == {"rollout@tiny"}
    assert (repo / "metrics/rollouts/tiny.json").read_bytes() == before
    assert stages_run(run(["dvc", "repro"], repo).stdout) == set()


def test_explanations_of_the_headline_are_deterministic_and_consistent(own_project):
    repo, _ = own_project  # a copy: running a stage outside DVC rewrites its timing file
    written = (repo / "metrics/explain/tiny.json").read_text()
    run([sys.executable, "stages/explain.py", "tiny"], repo)  # again, outside DVC
    assert (repo / "metrics/explain/tiny.json").read_text() == written  # same seed, same bytes
    out = json.loads(written)
    fused = json.loads((repo / "metrics/metrics.json").read_text())["tiny"]["fusion"]["resnet+rf"]
    # the exported headline is replicate 0 (the metrics' mse is the mean over the replicates)
    assert out["modalities"]["mse"]["intact"]["mean"] == pytest.approx(fused["seeds"]["mse"][0], rel=1e-3)
    assert out["modalities"]["max_abs_diff_vs_fusion_preds"] < 1e-4
    assert set(out["state_importance"]["groups"]) == {"joint positions", "joint velocities", "joint efforts",
                                                      "end-effector pose", "gripper"}
    assert len(out["saliency"]["frames"]) == 4
    for name in ("modalities", "state", "saliency"):
        assert (repo / f"plots/tiny/explain_{name}.png").stat().st_size > 1000


def test_killed_mid_write_then_resumed_gives_identical_metrics(project):
    """SIGKILL while featurize writes leaves nothing that looks complete; `dvc repro` then
    finishes and gives the same metrics, byte for byte, as the uninterrupted run."""
    repo, _ = project
    before = (repo / "metrics/metrics.json").read_text()
    env = {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}", "DVC_NO_ANALYTICS": "1"}
    # only the stage to kill is forced: the stages before it would just redo what they did
    proc = subprocess.Popen(["dvc", "repro", "--force", "--single-item", "featurize@tiny-vit"], cwd=repo, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    folder = repo / "data/features/tiny"
    deadline = time.time() + 240
    while not list(folder.glob("vit.tmp-*")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list(folder.glob("vit.tmp-*")), "the kill came too late to test anything"
    assert not (folder / "vit").exists()
    resumed = run(["dvc", "repro"], repo)
    redone = stages_redone(resumed.stdout)
    assert "featurize@tiny-vit" in redone
    assert (repo / "metrics/metrics.json").read_text() == before
    # DVC's run-cache may restore the stage without running it, and nothing after it re-runs: the
    # killed run's temporary is then still there, ignored by DVC (.dvcignore), until the next
    # stage that runs sweeps it (what every stage does first)
    assert json.loads(run(["dvc", "status", "--json"], repo).stdout or "{}") == {}
    run([sys.executable, "-c", "from dmlram.core.atomic import sweep_stale; sweep_stale()"], repo)
    assert not list(folder.glob("vit.tmp-*"))


def test_forced_refeaturize_with_identical_numbers_keeps_every_hash(project):
    """Timings live in metrics/timing, not in the features file: re-running featurize gives the
    same file hash, so nothing downstream is stale."""
    repo, _ = project

    def lock():
        return yaml.safe_load((repo / "dvc.lock").read_text())["stages"]

    def features_md5(stages):
        return next(o["md5"] for o in stages["featurize@tiny-resnet"]["outs"] if o["path"] == "data/features/tiny/resnet")

    before, lock_text = lock(), (repo / "dvc.lock").read_text()
    ran = stages_run(run(["dvc", "repro", "--force", "--single-item", "featurize@tiny-resnet"], repo).stdout)
    assert ran == {"featurize@tiny-resnet"}
    after = lock()
    assert features_md5(after) == features_md5(before)
    assert (repo / "dvc.lock").read_text() == lock_text  # no timing file in it: a byte-identical re-run changes nothing
    assert json.loads(run(["dvc", "status", "--json"], repo).stdout) == {}
    assert stages_run(run(["dvc", "repro"], repo).stdout) == set()


def test_tuning_the_image_head_does_not_refeaturize(project):
    repo, _ = project
    original = set_params(repo, **{"image.head.hidden": 8})
    try:
        status = set(json.loads(run(["dvc", "status", "--json"], repo).stdout or "{}"))
    finally:
        (repo / "params.yaml").write_text(original)
    assert status == {"train_image@tiny"}  # the heads of both backbones; no featurize


def commit_all(repo, message: str) -> None:
    run(f"git add -A && git commit -qm '{message}' --allow-empty", repo)


@pytest.fixture(scope="module")
def shared(project, tmp_path_factory):
    """A copy of the project with its results committed, a DVC remote (a local folder) set as
    default and pushed, and a bare git repository as `origin`: how a team shares one.
    (repo, origin, {path: its bytes as pushed} for the PUSHED outputs)."""
    repo = tmp_path_factory.mktemp("shared") / "project"
    shutil.copytree(project[0], repo, symlinks=True)
    assert stages_run(run(["dvc", "repro"], repo).stdout) == set()  # the copy is up to date
    storage = tmp_path_factory.mktemp("dvc-remote")
    run(["dvc", "remote", "add", "--default", "--force", "storage", str(storage)], repo)
    commit_all(repo, "results and a remote")
    run(["dvc", "push"], repo)
    origin = tmp_path_factory.mktemp("origin") / "project.git"
    run(["git", "init", "-q", "--bare", str(origin)], repo)
    run(["git", "remote", "add", "origin", str(origin)], repo)
    run("git push -q origin HEAD:main", repo)
    return repo, origin, {path: (repo / path).read_bytes() for path in PUSHED}


# outputs the fresh clone compares with what was pushed (the workspace itself may have moved on:
# an experiment run in it rewrites the exported headline)
PUSHED = ("data/features/tiny/vit/part-00000.parquet", "data/fusion/tiny/fusion-resnet+rf.parquet",
          "models/tiny/headline/fusion.safetensors")


def test_a_fresh_clone_pulls_every_output_and_has_nothing_to_run(shared, tmp_path):
    repo, origin, pushed = shared
    clone = tmp_path / "clone"
    run(["git", "clone", "-q", "-b", "main", str(origin), str(clone)], tmp_path)
    assert not (clone / "data").exists()
    run(["dvc", "pull"], clone)
    assert json.loads(run(["dvc", "status", "--json"], clone).stdout) == {}
    assert stages_run(run(["dvc", "repro"], clone).stdout) == set()
    for path in PUSHED:
        assert (clone / path).read_bytes() == pushed[path], path


def experiments(repo) -> dict[str, tuple[dict, dict]]:
    """{experiment name: (its params.yaml, its summary.json)} from `dvc exp show --json`."""
    out = {}
    for commit in json.loads(run(["dvc", "exp", "show", "--json"], repo).stdout):
        for exp in commit.get("experiments") or []:
            data = exp["revs"][0]["data"]
            out[exp["revs"][0]["name"]] = (data["params"]["params.yaml"]["data"],
                                           data["metrics"]["metrics/summary.json"]["data"])
    return out


@pytest.fixture(scope="module")
def headline_vit(shared):
    """`dvc exp run -S image.backbone=vit` in the shared project's workspace, as README says to try
    a variant: (the stages it ran, those it restored from DVC's run-cache, `dvc metrics diff`
    against the committed results). One experiment for the tests that read it: what re-ran, and
    how it travels through a git remote."""
    repo, _, _ = shared
    out = run(["dvc", "exp", "run", "--name", "headline-vit", "-S", "image.backbone=vit"], repo).stdout
    diff = run(["dvc", "metrics", "diff"], repo).stdout
    # back to the committed results (the experiment lives on in its git ref and the DVC cache),
    # so that an experiment queued after this one starts from them, whatever the test order
    run("git checkout -q -- . && dvc checkout --force -q", repo)
    return stages_run(out), stages_redone(out) - stages_run(out), diff


def test_changing_the_headline_backbone_reruns_only_what_depends_on_it(headline_vit):
    ran, restored, diff = headline_vit
    # fuse_strategies too: the strategies are fitted for the headline pair only; train_privileged
    # re-runs after the headline's check (data/headline.json) and gives the same bytes, so the
    # baseline rollouts (scripted, mean action, state model alone, privileged) read nothing that changed.
    # Where an earlier test ran the same change (the queued sweep has image.backbone=vit), DVC
    # restores some of these from its run-cache instead of running them: nothing outside them runs
    expected = {"headline", "train_privileged@tiny", "fuse_strategies@tiny", "evaluate", "export@tiny", "rollout@tiny",
                "explain@tiny", "plot@tiny"}
    assert ran <= expected and expected <= ran | restored, (ran, restored)
    assert "summary.json" in diff and "tiny.headline.pair" in diff
    assert len(diff.strip().splitlines()) <= 40, diff


def test_going_back_to_main_after_an_experiment_as_readme_says_leaves_nothing_to_rerun(shared, headline_vit):
    """The experiment wrote curves of other models (dvclive folders main does not have); README's
    way back (`git checkout -- . && make clean && dvc checkout`) leaves main's workspace as
    committed: git and DVC both clean, so the next experiment re-runs only what it changes."""
    repo, _, _ = shared
    run("git checkout -q -- . && make clean && dvc checkout -q", repo)
    assert run("git status --porcelain", repo).stdout.strip() == ""
    assert json.loads(run(["dvc", "status", "--json"], repo).stdout or "{}") == {}


@pytest.mark.parametrize("setting, listed", [
    ("image.backbone=vgg16", "image.compare"),  # a backbone this project knows, not compared here
    ("image.backbone=alexnet", "image.compare"),  # one it does not know
    ("state.regressor=xgb", "state.compare"),
])
def test_a_headline_outside_the_compared_models_is_refused_in_one_line(shared, setting, listed):
    """`dvc exp run -S ...` exactly as a user types it: the project's own line naming the list and
    how to add to it, before DVC looks for files no stage makes; nothing is left changed."""
    repo, _, _ = shared
    proc = run(["dvc", "exp", "run", "-S", setting], repo, check=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out
    assert "No such file or directory" not in out and "Traceback" not in out, out
    ours = [line for line in out.splitlines() if line.startswith("error: params.yaml: ")]
    assert len(ours) == 1 and f"in {listed}" in ours[0] and "add it there" in ours[0], out
    assert "failed to reproduce 'headline'" in out  # the first stage DVC ran, and the only one
    run("git checkout -q -- . && dvc checkout --force -q", repo)


def test_experiments_travel_through_a_git_remote_with_their_data(shared, headline_vit, tmp_path):
    repo, origin, _ = shared
    run(["dvc", "exp", "push", "origin", "headline-vit"], repo)  # git refs to origin, data to the DVC remote
    clone = tmp_path / "clone"
    run(["git", "clone", "-q", "-b", "main", str(origin), str(clone)], tmp_path)
    run(["dvc", "exp", "pull", "origin", "headline-vit"], clone)
    assert experiments(clone)["headline-vit"][1]["headline"] == "vit+rf"
    run(["dvc", "exp", "apply", "headline-vit"], clone)
    run(["dvc", "pull"], clone)
    assert json.loads((clone / "metrics/summary.json").read_text())["headline"] == "vit+rf"
    assert json.loads(run(["dvc", "status", "--json"], clone).stdout) == {}


def test_a_queued_sweep_runs_every_experiment(shared):
    repo, _, _ = shared
    run("dvc exp run --queue -S 'image.backbone=resnet,vit' -S evaluate.bootstrap=60", repo)
    # runs the queue's tasks in a queue worker, as `dvc queue start` does, and returns once they
    # are done (polling `dvc queue status`, a DVC process every few seconds, cost as much CPU)
    run(["dvc", "exp", "run", "--run-all", "--jobs", "1"], repo)
    status = run(["dvc", "queue", "status"], repo).stdout
    assert "Failed" not in status and "Queued" not in status and "Running" not in status, status
    assert status.count("Success") == 2, status
    swept = {summary["headline"] for params, summary in experiments(repo).values()
             if params["evaluate"]["bootstrap"] == 60}
    assert swept == {"resnet+rf", "vit+rf"}


def test_a_comment_edited_in_the_episode_source_reruns_fetch_and_nothing_after_it(own_project):
    """No hash of the code in the data: DVC re-runs fetch (its code is a dep), fetch re-makes
    every part (a finished run is never resumed), they come out byte-identical, and DVC stops there."""
    repo, _ = own_project
    source = repo / "src/dmlram/sources/sim.py"
    source.write_text(source.read_text() + "# a comment: no episode changes\n")
    raw = repo / "data/raw/tiny"
    raw_before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in raw.glob("part-*.parquet")}
    # PYTHONPATH=src: the stages import this copy's code (the edited one), not the installed project's
    assert stages_run(run("PYTHONPATH=src dvc repro", repo).stdout) == {"fetch@tiny"}
    raw_after = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in raw.glob("part-*.parquet")}
    assert raw_after.keys() == raw_before.keys()
    assert all(raw_after[n][0] != raw_before[n][0] for n in raw_before)  # re-made, not kept
    assert all(raw_after[n][1] == raw_before[n][1] for n in raw_before)


def test_a_scene_change_that_changes_the_frames_remakes_every_part(own_project):
    """The stale-data trap: an edit to the scene re-runs fetch, and fetch must not keep the parts
    the old code wrote (they carry the same params' fingerprint)."""
    repo, _ = own_project
    scene = repo / "src/dmlram/sources/scene.py"
    text = scene.read_text()
    assert "rng.uniform(-0.08, 0.08, 3)" in text  # each object's colour jitter
    scene.write_text(text.replace("rng.uniform(-0.08, 0.08, 3)", "rng.uniform(-0.08, 0.08, 3) * 0.5"))
    raw = repo / "data/raw/tiny"
    before = {p.name: p.read_bytes() for p in raw.glob("part-*.parquet")}
    run("PYTHONPATH=src dvc repro --single-item fetch@tiny", repo)  # this copy's (edited) code
    after = {p.name: p.read_bytes() for p in raw.glob("part-*.parquet")}
    assert after.keys() == before.keys() and all(after[n] != before[n] for n in before)
    assert not (raw / ".fetch-run.json").exists()


def test_changing_the_forest_reruns_rf_stages_and_their_fusions_only(own_project):
    repo, _ = own_project
    ran, _ = repro_with(repo, **{"state.rf.n_estimators": 6})
    # rf is the headline's regressor: its export and the hybrid fusions re-run, and the privileged control (whose head
    # falls back on state.regressor where the scene names none, so it lists `state`) with its DAgger rounds
    assert ran == {"train_state@tiny-rf", "train_privileged@tiny", "fuse@tiny", "fuse_strategies@tiny", "evaluate", "export@tiny",
                   "dagger@tiny", "rollout_baselines@tiny", "rollout@tiny",
                   "explain@tiny", "plot@tiny"}
