"""evaluate: metrics/metrics.json (every model, in full), metrics/summary.json (the compact
top-level DVC metrics) and metrics/tables.md (the paper's tables beside ours)."""

import json

from dmlram.core import layout
from dmlram.core.atomic import write_json, write_text
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.contract import read_meta
from dmlram.data.features import embedded_with
from dmlram.data.language import not_run_reason
from dmlram.data.preds import read_preds, read_preds_info
from dmlram.data.windows import read_windows
from dmlram.evaluation.metrics import CI_LEVEL
from dmlram.evaluation.report import compact_summary, evaluate_dataset, load_paper_tables, paper_counterpart, tables_markdown


def weights_label(features: dict) -> str:
    return features["weights_used"] if features["weights_used"] != "file" else f"file {features['weights_detail']}"


def preds_on_test(path, windows, replicates: int):
    """(a function reading the test rows' predictions (R, N, A) of a predictions file, the
    model's info): the file and its metadata (`replicates` training replicates) are checked now,
    before any work; the predictions read when scored."""
    return (lambda: read_preds(path, windows, split="test")[0]), read_preds_info(path, replicates)


@stage_main
def main() -> None:
    _, params = stage_setup(__doc__)
    paper = load_paper_tables()
    headline = (params.image.backbone, params.state.regressor)
    seeds = params.seeds
    metrics, summary, twins = {}, {"headline": layout.pair(*headline)}, {}
    for d in params.datasets:
        # the test rows only; each model's test predictions are read when it is scored, then
        # reduced to its scores and per-episode sums (report.evaluate_dataset)
        windows = read_windows(layout.windows_dir(d), split="test")
        train, val = (read_windows(layout.windows_dir(d), split=s) for s in ("train", "val"))  # the fitted baselines
        preds, weights, precision = {"image": {}, "state": {}, "fusion": {}}, {}, {}
        for b in params.image.compare:
            preds["image"][b], info = preds_on_test(layout.preds_path(d, layout.image_model(b)), windows, seeds)
            weights[b] = weights_label(info["features"])
            precision[b] = embedded_with(info["features"])
        fit_rows = {}
        for r in params.state.compare:
            preds["state"][r], info = preds_on_test(layout.preds_path(d, layout.state_model(r)), windows, seeds)
            fit_rows[r] = info.get("fit_rows")
        for b in params.image.compare:
            for r in params.state.compare:
                preds["fusion"][layout.pair(b, r)], _ = preds_on_test(layout.preds_path(d, layout.fusion_model(b, r)),
                                                                 windows, seeds)
        b = params.image.backbone  # the strategies are fitted for the headline pair only (fuse_strategies)
        language_skipped = not_run_reason(layout.language_dir(d))
        fits = layout.strategy_fits(params.fusion.compare, params.language.encoder, language=language_skipped is None)
        spatial = [layout.SPATIAL] + ([layout.SPATIAL_LANGUAGE] if language_skipped is None else [])  # train_spatial's
        preds[layout.SPATIAL] = {n: preds_on_test(layout.preds_path(d, n), windows, seeds)[0] for n in spatial}
        preds["strategies"] = {b: {name: preds_on_test(layout.strategies_dir(d, b) / layout.strategy_file(name), windows, seeds)[0]
                                   for name, _, _ in fits}}
        if not_run_reason(layout.privileged_dir(d)) is None:  # the privileged control: sim datasets only
            preds[layout.PRIVILEGED] = {layout.PRIVILEGED: preds_on_test(layout.preds_path(d, layout.PRIVILEGED), windows, seeds)[0]}
        if params.end_to_end.enabled:  # and its language-conditioned twin where the instructions vary
            e2e = [layout.END_TO_END] + ([layout.END_TO_END_LANGUAGE] if language_skipped is None else [])
            preds[layout.END_TO_END] = {n: preds_on_test(layout.preds_path(d, n), windows, seeds)[0] for n in e2e}
        metrics[d] = evaluate_dataset(windows, preds, weights=weights, embedded_with=precision, headline=headline,
                                      n_boot=params.evaluate.bootstrap, ci=CI_LEVEL, seed=params.seed,
                                      replicates=seeds, train=train, val=val, language_skipped=language_skipped)
        if not params.end_to_end.enabled:
            metrics[d]["end_to_end_not_run"] = ("Not run: end_to_end.enabled is false (it costs more than the rest of a model "
                                                "row; docs/performance.md). `dvc exp run -S end_to_end.enabled=true` adds it.")
        metrics[d]["state_fit_rows"] = fit_rows  # rows each state-model fit used (state.rf.max_rows)
        summary[d] = compact_summary(metrics[d])
        twins[d] = paper_counterpart(read_meta(layout.raw_dir(d)))
    write_json(layout.METRICS_FULL, metrics)
    write_json(layout.SUMMARY, summary)
    rollouts = {d: json.loads(layout.rollouts_path(d).read_text())[d] for d in params.datasets
                if layout.rollouts_path(d).is_file()}
    write_text(layout.TABLES, tables_markdown(metrics, twins, paper, rollouts))


if __name__ == "__main__":
    main()
