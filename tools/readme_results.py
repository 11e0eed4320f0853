"""The results tables of README (a compact one, COMPACT_ROWS) and docs/results.md (every row),
made from the committed outputs (metrics/*.json), so that a number on either page is always
what `dvc repro` wrote.

    python tools/readme_results.py            # rewrite the tables
    python tools/readme_results.py --check    # exit 1 if a table differs (tests run this)

docs/results.md's second table is the real Bridge slice's, from the committed outputs of its
experiment (`bench/results/real-bridge_debug/metrics/`, copied from the run its command makes).
"""

import json
import sys
from pathlib import Path

import generated_block

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results.md"
# README's rows (<= 15): the baselines to beat, the headline and its inputs, the controls that say
# whether the fusion is multimodal and pre-training helps, language, and the closed loop
COMPACT_ROWS = (
    "test episodes (windows)", "baseline: mean", "baseline: knn state", "image model: {backbone}", "state: {regressor}",
    "**headline {headline}** ({backbone}: {weights})",
    "headline minus its better input model (paired; smallest difference detectable at 80% power)",
    "headline minus stack_state, the late CNN without the image input (is the gain multimodal?)",
    "{backbone} image model, ImageNet minus random weights (paired)",
    "spatial variant: keypoints on the frozen {spatial} maps, with the state",
    "privileged control: a state head given the true object and target poses (no frames)",
    "late_language minus late, i.e. with minus without the instruction (paired)",
    "closed loop, fresh conditions: successes of scripted / headline / image only / state only / mean action",
    "closed loop, fresh conditions: successes of corrective expert / privileged / privileged after DAgger / spatial / "
    "spatial with language / scripted taking the nearer object",
    "closed loop, fresh conditions: headline vs state only, McNemar exact p",
    "closed loop, fresh conditions: perceive, then act (the privileged control on poses perceived from the first frame) / "
    "its blind control / the same control on the true poses; perceived vs blind, McNemar exact p",
)
START, END = "<!-- results: tools/readme_results.py -->", "<!-- /results -->"
REAL = ROOT / "bench" / "results" / "real-bridge_debug"  # its metrics/ folder, as the experiment wrote it
REAL_START, REAL_END = "<!-- real results: tools/readme_results.py -->", "<!-- /real results -->"



def p_value(p: float) -> str:
    """A p-value to four decimals, or `< 0.0001` where those would read 0."""
    return "< 0.0001" if p < 0.0001 else f"{p:.4f}"

def interval(block: dict) -> str:
    lo, hi = block["ci95"]["mse"]
    return f"{block['mse']:.3f} [{lo:.3f}, {hi:.3f}]"


def diff(block: dict) -> str:
    return f"{block['mse_diff']:+.3f} [{block['lo']:+.3f}, {block['hi']:+.3f}]"


def paired(block: dict) -> str:
    """A paired difference of metrics.json, with the smallest one this run could detect."""
    lo, hi = block["ci95"]
    return f"{block['mse_difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] (detectable: {block['detectable_80']:.3f})"


def weights(metrics: dict, backbone: str) -> str:
    return "ImageNet" if metrics["weights"][backbone] == "imagenet" else "random weights"


def _spatial_backbone(root: Path, headline_backbone: str) -> str:
    """Whose maps the spatial variant read: the params of the run (spatial.backbone)."""
    import yaml

    path = root / "params.yaml"
    params = yaml.safe_load(path.read_text()) if path.is_file() else {}
    return (params.get("spatial") or {}).get("backbone") or headline_backbone  # a run before the spatial variant


def best(models: dict) -> str:
    return min(models, key=lambda name: models[name]["mse"])


def table(root: Path = ROOT, compact: bool = False) -> str:
    metrics = json.loads((root / "metrics/metrics.json").read_text())
    summary = json.loads((root / "metrics/summary.json").read_text())
    datasets = [d for d in summary if d != "headline"]
    backbone, regressor = summary["headline"].split("+")
    spatial_backbone = _spatial_backbone(root, backbone)
    rows = {}

    for d in datasets:
        def add(label, cell, d=d):  # a row's cell for this dataset ("-" where another has no such row)
            rows.setdefault(label, {})[d] = cell

        m, s = metrics[d], summary[d]
        rollouts = json.loads((root / f"metrics/rollouts/{d}.json").read_text())[d]
        add("test episodes (windows)", f"{m['test']['episodes']} ({m['test']['rows']})")
        for name in m["baseline"]:
            add(f"baseline: {name.replace('_', ' ')}", interval(m["baseline"][name]))
        add(f"image model: {backbone}", f"{backbone} ({weights(m, backbone)}): {interval(m['image'][backbone])}")
        image = best(m["image"])
        add("image model of lowest test MSE (picked on test, so optimistic)",
            f"{image} ({weights(m, image)}): {interval(m['image'][image])}")
        add(f"state: {regressor}", interval(m["state"][regressor]))
        add(f"**headline {summary['headline']}** ({backbone}: {weights(m, backbone)})", f"**{interval(m['fusion'][summary['headline']])}**")
        add("headline: test MSE's standard deviation over the seeds", f"{s['headline']['mse_seed_sd']:.3f}")
        head = m["headline"]
        add("headline minus its better input model (paired; smallest difference detectable at 80% power)",
            f"{head['vs_best_input']['model']}: {paired(head['vs_best_input'])}")
        if "vs_stacker" in head:
            add("headline minus stack_state, the late CNN without the image input (is the gain multimodal?)",
                paired(head["vs_stacker"]))
        fused = m["fusion"][summary["headline"]]
        if "gripper" in fused:
            g = fused["gripper"]
            add("headline: motion MSE (6 dims) / gripper balanced accuracy",
                f"{fused['motion']['mse']:.3f} / {g['balanced_accuracy']:.3f} [{g['balanced_accuracy_ci95'][0]:.3f}, "
                f"{g['balanced_accuracy_ci95'][1]:.3f}]")
        e2e = m.get("end_to_end", {}).get("end_to_end")
        add("end-to-end baseline from pixels (a small CNN + state MLP, no frozen backbone)",
            interval(e2e) if e2e else "not run in the default (`-S end_to_end.enabled=true`)")
        if "vs_end_to_end" in head:
            add("headline minus the end-to-end baseline (paired)", paired(head["vs_end_to_end"]))
        pair = best(m["fusion"])
        add("pair of lowest test MSE (picked on test, so optimistic)",
            f"{pair} ({weights(m, pair.split('+')[0])}): {interval(m['fusion'][pair])}")
        spatial = m.get("spatial", {}).get("spatial")
        if spatial:
            add(f"spatial variant: keypoints on the frozen {spatial_backbone} maps, with the state", interval(spatial))
            add("headline minus the spatial variant (paired)", paired(head["vs_spatial"]))
        if "privileged" in m:
            add("privileged control: a state head given the true object and target poses (no frames)",
                interval(m["privileged"]["privileged"]))
        ablation = m.get("pretraining", {}).get(backbone, {}).get("image")
        if ablation:
            lo, hi = ablation["ci95"]
            add(f"{backbone} image model, ImageNet minus random weights (paired)",
                f"{ablation['pretrained_minus_random']:+.3f} [{lo:+.3f}, {hi:+.3f}]")
        language = m.get("language", {})
        for name, without in (("late_language", "late"), ("early_language", "early"), ("spatial_language", "spatial"),
                              ("end_to_end_language", "end_to_end")):
            r = language.get(name, {})
            said = ("not fitted: one instruction for every episode" if "one instruction" in language["skipped"]
                    else language["skipped"]) if "skipped" in language else "-"
            add(f"{name} minus {without}, i.e. with minus without the instruction (paired)",
                paired(r["minus_without"]) if r.get("minus_without") else said)
            if name in ("late_language", "early_language"):
                add(f"{name}: pre-trained minus random-weight text encoder (paired)",
                    paired(r["minus_random_encoder"]) if r.get("minus_random_encoder") else "-")
        policies = ("scripted", "headline", "image_only", "state_only", "mean_action")
        for key, label in (("test_episodes", "test episodes"), ("fresh_conditions", "fresh conditions")):
            block = rollouts.get(key)
            if not block:
                continue
            add(f"closed loop, {label}: successes of scripted / headline / image only / state only / mean action",
                " / ".join(str(block[p]["successes"]) for p in policies) + f" of {block['headline']['episodes']}")
            add(f"closed loop, {label}: successes of corrective expert / privileged / privileged after DAgger / spatial / "
                "spatial with language / scripted taking the nearer object", " / ".join(
                    str(block[p]["successes"]) if p in block else "-" for p in (
                        "corrective_expert", "privileged", "privileged_dagger", "spatial", "spatial_language", "scripted_nearer"))
                + f" of {block['headline']['episodes']}")
            if "perceived" in block:  # perceive@D taught perception
                controller = next(n for n in ("privileged_dagger", "privileged") if n in block)
                mc = block["perceived"].get("paired", {}).get("vs_perceived_blind")
                add(f"closed loop, {label}: perceive, then act (the privileged control on poses perceived from the first "
                    "frame) / its blind control / the same control on the true poses; perceived vs blind, McNemar exact p",
                    " / ".join(str(block[n]["successes"]) if n in block else "-" for n in ("perceived", "perceived_blind",
                                                                                         controller))
                    + f" of {block['perceived']['episodes']}" + (f"; p {p_value(mc['mcnemar_exact_p'])}" if mc else ""))
            for name in ("spatial_dagger", "spatial_language_dagger"):  # with dagger.spatial: true
                if name in block:
                    add(f"closed loop, {label}: {name.replace('_', ' ')}, successes", f"{block[name]['successes']} of "
                        f"{block[name]['episodes']}")
            for name in ("headline", "spatial", "headline_language", "spatial_language", "spatial_language_dagger",
                         "perceived", "perceived_blind"):
                o = block.get(name, {}).get("outcomes")
                if o and "scripted_nearer" in block:  # two objects: which one was lifted
                    add(f"closed loop, {label}: {name.replace('_', ' ')} lifted the named / the other / no object",
                        f"{o['named']} / {o['other']} / {o['nothing']}")
            for name, vs in (("headline_language", "headline"), ("headline_language_blind", "headline_language"),
                             ("spatial_language_blind", "spatial_language"),
                             ("spatial_language_dagger_blind", "spatial_language_dagger"), ("end_to_end", "headline"),
                             ("end_to_end_language", "end_to_end")):
                mc = block.get(vs, {}).get("paired", {}).get(f"vs_{name}")
                add(f"closed loop, {label}: {name.replace('_', ' ')}, successes ({vs.replace('_', ' ')} vs it: McNemar p)",
                    f"{block[name]['successes']} of {block[name]['episodes']} (p {mc['mcnemar_exact_p']:.2f})" if mc else "-")
            mc = block["headline"].get("paired", {}).get("vs_state_only")
            if mc:
                d = mc.get("design")
                power = (f"; power {d['power']:.2f} for a +0.30 difference (designed), 80% needs "
                         f"{d['conditions_for_80pct_power'] or '> 2000'} conditions" if d else "")
                add(f"closed loop, {label}: headline vs state only, McNemar exact p", f"{mc['mcnemar_exact_p']:.2f}{power}")
        for name, w in ((n, b["swap"]) for n, b in rollouts.get("fresh_swapped", {}).items() if "swap" in b):
            add(f"instruction swap, fresh conditions: {name.replace('_', ' ')} lifted the named object both times / the same "
                "object whichever was named / neither", f"{w['follows_instruction']} / {w['same_object']} / {w['neither']} "
                                                        f"of {w['conditions']}")
    seeds = m["fusion"][summary["headline"]]["seeds"]["replicates"]
    if compact:
        names = {"backbone": backbone, "regressor": regressor, "headline": summary["headline"],
                 "weights": weights(metrics[datasets[0]], backbone), "spatial": spatial_backbone}
        wanted = [label.format(**names) for label in COMPACT_ROWS]
        rows = {label: rows[label] for label in wanted if label in rows}
    lines = [f"| test MSE (standardised actions), mean over {seeds} training seeds, 95% interval over test episodes "
             f"and seeds | {' | '.join(datasets)} |",
             "|---|" + "---|" * len(datasets)]
    lines += [f"| {label} | {' | '.join(cells.get(d, '-') for d in datasets)} |" for label, cells in rows.items()
              if any(cell != "-" for cell in cells.values())]  # a row no dataset of this run has is left out
    return "\n".join(lines)


if __name__ == "__main__":
    tool = "tools/readme_results.py"
    sys.exit(generated_block.main(__doc__, README, START, END, lambda: table(compact=True), tool)
             or generated_block.main(__doc__, RESULTS, START, END, table, tool, more=[(REAL_START, REAL_END, lambda: table(REAL))]))
