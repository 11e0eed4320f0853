"""Where every stage reads and writes: the one place that spells the file names.

dvc.yaml repeats these paths (DVC needs them literally); tests/test_dvc_deps.py checks that the
stages' declared outputs and these functions agree.
"""

from __future__ import annotations

from pathlib import Path

DATA = Path("data")
METRICS = Path("metrics")
PLOTS = Path("plots")
MODELS = Path("models")
DVCLIVE = Path("dvclive")

METRICS_FULL = METRICS / "metrics.json"  # every model, every dimension: an ordinary output
SUMMARY = METRICS / "summary.json"  # the compact top-level DVC metrics
TABLES = METRICS / "tables.md"


def raw_dir(dataset: str) -> Path:
    return DATA / "raw" / dataset


def windows_dir(dataset: str) -> Path:
    return DATA / "windows" / dataset


def features_dir(dataset: str, backbone: str) -> Path:
    """One features part per steps part, same file names (dmlram.features)."""
    return DATA / "features" / dataset / backbone


def image_model(backbone: str) -> str:
    return f"image-{backbone}"


def state_model(regressor: str) -> str:
    return f"state-{regressor}"


def fusion_model(backbone: str, regressor: str) -> str:
    return f"fusion-{backbone}+{regressor}"


def pair(backbone: str, regressor: str) -> str:
    return f"{backbone}+{regressor}"


def fusion_dir(dataset: str) -> Path:
    """Every late-fusion pair of a dataset, written by one stage (fuse@D): fusion-B+R.parquet
    (predictions) and fusion-B+R.pt (the refit model)."""
    return DATA / "fusion" / dataset


def _is_fusion(model: str) -> bool:
    return model.startswith("fusion-")


def preds_path(dataset: str, model: str) -> Path:
    folder = fusion_dir(dataset) if _is_fusion(model) else DATA / "preds" / dataset
    return folder / f"{model}.parquet"


def model_path(dataset: str, model: str) -> Path:
    """A fitted model: torch modules as .pt, scikit-learn estimators as .pkl."""
    if _is_fusion(model):
        return fusion_dir(dataset) / f"{model}.pt"
    ext = ".pkl" if model.startswith("state-") else ".pt"
    return DATA / "models" / dataset / f"{model}{ext}"


def strategies_dir(dataset: str, backbone: str) -> Path:
    """The fusion strategies other than late for backbone B: <strategy>.parquet (predictions)
    and <strategy>.pt (the refit model)."""
    return DATA / "strategies" / dataset / backbone


def strategy_curves_dir(dataset: str, backbone: str) -> Path:
    return DVCLIVE / dataset / f"strategies-{backbone}"


def headline_dir(dataset: str) -> Path:
    return MODELS / dataset / "headline"


def fusion_curves_dir(dataset: str) -> Path:
    return DVCLIVE / dataset / "fusion"


def curves_dir(dataset: str, model: str) -> Path:
    return (fusion_curves_dir(dataset) if _is_fusion(model) else DVCLIVE / dataset) / model


def plots_dir(dataset: str) -> Path:
    return PLOTS / dataset


def timing_path(stage: str) -> Path:
    """Wall times and throughput of one stage run: kept out of cached outputs so that a re-run
    with identical results gives identical hashes."""
    return METRICS / "timing" / f"{stage}.json"
