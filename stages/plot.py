"""plot@D: Figures 2-4 per dataset, the strategies' and what language buys, and the headline pair's
predicted-vs-actual plot and data."""

import json

import numpy as np
import pandas as pd

from dmlram.core import layout
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.errors import ContractError
from dmlram.data.preds import read_preds
from dmlram.data.windows import read_windows
from dmlram.evaluation.plots import embedded_with_line, language_differences, metric_bars, pred_vs_actual


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    path = layout.METRICS_FULL
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (evaluate writes it)")
    metrics = json.loads(path.read_text())
    d, b, r = args.dataset, params.image.backbone, params.state.regressor
    if d not in metrics:
        raise ContractError(f"{path}: has no results for {d}; run `dvc repro`")
    headlines = {"image": b, "state": r, "fusion": layout.pair(b, r), "strategies": "late"}
    for group in layout.FIGURES:
        if group in metrics[d]:
            metric_bars(metrics[d], group, d, layout.figure_path(d, group), headlines[group])
    language_differences(metrics[d].get("language"), d, layout.language_plot_path(d))
    windows = read_windows(layout.windows_dir(d), split="test")  # the test rows only
    # replicate 0: the model exported and rolled out (the tables average every replicate)
    preds, _ = read_preds(layout.preds_path(d, layout.fusion_model(b, r)), windows, split="test", replicate=0)
    actual, predicted = windows.action, windows.to_raw(preds)
    names = windows.norm["action_names"]
    title = (f"{d}: headline {layout.pair(b, r)} (replicate 0, the exported model), test episodes\n"
             f"{embedded_with_line({b: metrics[d]['precision'][b]})}")
    png, csv = layout.headline_scatter_paths(d)
    pred_vs_actual(actual, predicted, names, title, png)
    rows = pd.DataFrame({
        "dimension": np.repeat(np.array(names)[None], len(windows), 0).ravel(),
        "actual": actual.ravel(), "predicted": predicted.ravel()})
    with atomic_path(csv) as tmp:
        rows.to_csv(tmp, index=False, float_format="%.6g")


if __name__ == "__main__":
    main()
