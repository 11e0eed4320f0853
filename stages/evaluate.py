"""evaluate: metrics/metrics.json, summary.json, tables.md, and the headline model export."""

import json
from pathlib import Path

from dmlram.atomic import write_json, write_text
from dmlram.contract import read_meta
from dmlram.crossfit import read_preds
from dmlram.cli import stage_main, stage_setup
from dmlram.predictor import export_headline
from dmlram.report import evaluate_dataset, load_paper_tables, paper_counterpart, tables_markdown
from dmlram.windows import read_windows


@stage_main
def main() -> None:
    _, params = stage_setup(__doc__)
    paper = load_paper_tables()
    headline = (params.image.backbone, params.state.regressor)
    metrics, summary, twins = {}, {"headline": "+".join(headline)}, {}
    for d in params.datasets:
        windows = read_windows(Path("data/windows") / d)
        preds_dir = Path("data/preds") / d
        preds, weights, image_info = {"image": {}, "state": {}, "fusion": {}}, {}, {}
        for b in params.image.compare:
            preds["image"][b], image_info[b] = read_preds(preds_dir / f"image-{b}.parquet", windows)
            f = image_info[b]["features"]
            weights[b] = f["weights_used"] if f["weights_used"] != "file" else f"file {f['weights_detail']}"
        for r in params.state.compare:
            preds["state"][r], _ = read_preds(preds_dir / f"state-{r}.parquet", windows)
        for b in params.image.compare:
            for r in params.state.compare:
                preds["fusion"][f"{b}+{r}"], _ = read_preds(preds_dir / f"fusion-{b}+{r}.parquet", windows)
        metrics[d], summary[d] = evaluate_dataset(windows, preds, weights, headline, params.evaluate.bootstrap,
                                                  params.evaluate.ci, params.seed)
        twins[d] = paper_counterpart(read_meta(Path("data/raw") / d / "steps.parquet"))
        info = image_info[headline[0]]
        export_headline(Path("models") / d / "headline", d, *headline, windows.norm, info["features"],
                        info["head"], params.seed, Path("data/models") / d)
    write_json("metrics/metrics.json", metrics)
    write_json("metrics/summary.json", summary)
    write_text("metrics/tables.md", tables_markdown(metrics, twins, paper))


if __name__ == "__main__":
    main()
