"""Where every stage reads and writes: the one place that spells the file names.

dvc.yaml repeats these paths (DVC needs them literally); tests/test_dvc_deps.py checks that the
stages' declared outputs and these functions agree.
"""

from __future__ import annotations

from pathlib import Path

from dmlram.core.params import LANGUAGE_STRATEGIES, TEXT_RANDOM_SUFFIX, backbone_architecture

DATA = Path("data")
METRICS = Path("metrics")
PLOTS = Path("plots")
MODELS = Path("models")
DVCLIVE = Path("dvclive")

METRICS_FULL = METRICS / "metrics.json"  # every model, every dimension: an ordinary output
SUMMARY = METRICS / "summary.json"  # the compact top-level DVC metrics
TABLES = METRICS / "tables.md"
HEADLINE = DATA / "headline.json"  # the headline pair, checked against the compared models (stages/headline.py)
# the files inside a folder of parts (raw, features, windows) and of the policy folder
INDEX_FILE = "meta.json"  # a raw or features folder's index, written last
WINDOW_PARTS_FILE = "parts.json"  # the windows folder's list of parts
NORM_FILE = "norm.json"  # train-split statistics (the windows folder's, and the policy folder's copy)
OLD_STEPS_FILE = "steps.parquet"  # the single-file raw layout of older versions (recognised, removed)
POLICY_MANIFEST = "headline.json"
POLICY_FILES = {"image_head": "image_head.safetensors", "state_model": "state_model.skops",
                "fusion": "fusion.safetensors", "norm": NORM_FILE}
PAPER_TABLES = Path("reference/paper_tables.json")
FIGURES = {"image": "fig2_image_models.png", "state": "fig3_state_models.png", "fusion": "fig4_fusion_models.png",
           "strategies": "fig5_fusion_strategies.png"}  # the paper's Figures 2-4 and the strategies'
NETWORK_SUFFIX = ".safetensors"  # torch modules (dmlram.models.training.SavedModule)
ESTIMATOR_SUFFIX = ".skops"  # scikit-learn estimators (dmlram.models.state.save_estimator)


def raw_dir(dataset: str) -> Path:
    return DATA / "raw" / dataset


def windows_dir(dataset: str) -> Path:
    return DATA / "windows" / dataset


def features_dir(dataset: str, backbone: str, replicate: int | None = None) -> Path:
    """One features part per steps part, same file names (dmlram.data.features). A random twin
    (`<arch>_random`) is featurized once per training replicate, each with its own random
    weights (`init_dir`): with `replicate`, the folder replicate r's models read."""
    root = DATA / "features" / dataset / backbone
    if replicate is None or not backbone_architecture(backbone)[1]:
        return root
    return root / init_dir(replicate)


def init_dir(replicate: int) -> str:
    """The sub-folder of a random twin's features holding the initialisation of replicate r."""
    return f"init-{replicate}"


def image_model(backbone: str) -> str:
    return f"image-{backbone}"


def state_model(regressor: str) -> str:
    return f"state-{regressor}"


def fusion_model(backbone: str, regressor: str) -> str:
    return f"fusion-{backbone}+{regressor}"


def pair(backbone: str, regressor: str) -> str:
    return f"{backbone}+{regressor}"


def strategy_model(strategy: str, backbone: str, regressor: str) -> str:
    """A fusion strategy's model id: early (and early_language) reads no regressor's predictions, hybrid does."""
    return f"{strategy}-{backbone}" if strategy.startswith("early") else f"{strategy}-{pair(backbone, regressor)}"


def image_dir(dataset: str) -> Path:
    """Every image head of a dataset, written by one stage (train_image@D): image-B.parquet
    (predictions) and image-B.safetensors (the refit head)."""
    return DATA / "image" / dataset


def fusion_dir(dataset: str) -> Path:
    """Every late-fusion pair of a dataset, written by one stage (fuse@D): fusion-B+R.parquet
    (predictions) and fusion-B+R.safetensors (the refit model)."""
    return DATA / "fusion" / dataset


END_TO_END = "end_to_end"  # the end-to-end baseline's model id (dmlram.models.end_to_end)
END_TO_END_LANGUAGE = "end_to_end_language"  # its language-conditioned twin, where the instructions vary


def end_to_end_dir(dataset: str) -> Path:
    """The end-to-end baseline of a dataset (train_end_to_end@D): end_to_end.parquet
    (predictions) and end_to_end.safetensors (replicate 0), likewise end_to_end_language.* where
    the instructions vary, or only NOT_RUN_FILE when it is off."""
    return DATA / "end_to_end" / dataset


def language_dir(dataset: str) -> Path:
    """The instructions' embeddings of a dataset (embed_language@D; dmlram.data.language)."""
    return DATA / "language" / dataset


def privileged_dir(dataset: str) -> Path:
    """The privileged control of a sim dataset (train_privileged@D; dmlram.models.privileged):
    PRIVILEGED.parquet (predictions) and PRIVILEGED.skops (replicate 0), or only NOT_RUN_FILE
    for a recorded dataset, whose scene nobody knows."""
    return DATA / "privileged" / dataset


PRIVILEGED = "privileged"  # the privileged control's model id
PRIVILEGED_DAGGER = "privileged_dagger"  # the privileged control after the DAgger rounds
DAGGER_FILE = "dagger.json"  # the DAgger rounds' record (dagger@D)


def dagger_dir(dataset: str) -> Path:
    """The DAgger rounds of a sim dataset's privileged control (dagger@D; dmlram.analysis.rollout.dagger):
    PRIVILEGED_DAGGER.skops and DAGGER_FILE, or only NOT_RUN_FILE (dagger.rounds: 0, a recorded
    dataset, or a regressor the rounds do not refit)."""
    return DATA / "dagger" / dataset


PERCEPTION = "perception"  # perceive, then act: the head that says where the named object is (perceive@D)
PERCEPTION_FILE = "perception.json"  # its info and its errors on the val layouts


def perception_dir(dataset: str) -> Path:
    """Perceive, then act (perceive@D; dmlram.models.perception): PERCEPTION.safetensors and
    PERCEPTION_FILE, or only NOT_RUN_FILE (perception.layouts 0, a recorded dataset)."""
    return DATA / "perception" / dataset


DAGGER_SUFFIX = "_dagger"  # a model after DAgger rounds: privileged_dagger, spatial_dagger, spatial_language_dagger


def spatial_dagger_dir(dataset: str) -> Path:
    """The DAgger rounds of a sim dataset's spatial variant (dagger_spatial@D): <model>_dagger.safetensors
    (the language twin where the instructions vary, else spatial) and DAGGER_FILE, or only NOT_RUN_FILE."""
    return DATA / "dagger_spatial" / dataset


SPATIAL = "spatial"  # the spatial variant of the image model (dmlram.models.spatial)
SPATIAL_LANGUAGE = "spatial_language"  # its language-conditioned twin, where the instructions vary


def spatial_dir(dataset: str) -> Path:
    """The spatial models of a dataset (train_spatial@D): spatial.parquet (predictions) and
    spatial.safetensors (replicate 0), likewise spatial_language.* where the instructions vary,
    or only NOT_RUN_FILE for a recorded dataset whose frames are not square."""
    return DATA / "spatial" / dataset

NOT_RUN_FILE = "not_run.json"  # what a stage whose model is switched off writes instead (why, and how to turn it on)


def write_not_run(folder: Path, reason: str, **more) -> None:
    """What a stage writes into its output `folder` instead of a model it does not make: why, and
    how to turn it on (`more`); `dmlram.data.language.not_run_reason` reads it back."""
    from dmlram.core.atomic import write_json

    write_json(Path(folder) / NOT_RUN_FILE, {"reason": reason, **more})

# the models whose stage writes all of a dataset's models of that kind into one folder
_ONE_STAGE_PER_KIND = {"image": image_dir, "fusion": fusion_dir, END_TO_END: end_to_end_dir, PRIVILEGED: privileged_dir,
                       SPATIAL: spatial_dir, PERCEPTION: perception_dir}


def _kind(model: str) -> str:
    for kind in (END_TO_END, SPATIAL):  # a model and its language twin
        if model.startswith(kind):
            return kind
    return model.split("-", 1)[0]


def preds_path(dataset: str, model: str) -> Path:
    folder = _ONE_STAGE_PER_KIND.get(_kind(model), lambda d: DATA / "preds" / d)(dataset)
    return folder / f"{model}.parquet"


def model_path(dataset: str, model: str) -> Path:
    """A fitted model: torch modules as .safetensors beside their predictions, scikit-learn
    estimators (the state models, one stage each) as .skops in data/models/D/ (neither is pickle)."""
    if model == PRIVILEGED_DAGGER:
        return dagger_dir(dataset) / f"{model}{ESTIMATOR_SUFFIX}"
    if _kind(model) == SPATIAL and model.endswith(DAGGER_SUFFIX):
        return spatial_dagger_dir(dataset) / f"{model}{NETWORK_SUFFIX}"
    if _kind(model) == PRIVILEGED:  # a state regressor, in its own stage's folder
        return privileged_dir(dataset) / f"{model}{ESTIMATOR_SUFFIX}"
    if _kind(model) in _ONE_STAGE_PER_KIND:
        return _ONE_STAGE_PER_KIND[_kind(model)](dataset) / f"{model}{NETWORK_SUFFIX}"
    return DATA / "models" / dataset / f"{model}{ESTIMATOR_SUFFIX}"


def strategies_root(dataset: str) -> Path:
    """Every fusion strategy other than late of a dataset, one folder per backbone, written by
    one stage (fuse_strategies@D)."""
    return DATA / "strategies" / dataset


def strategies_dir(dataset: str, backbone: str) -> Path:
    """The fusion strategies other than late for backbone B: <strategy>.parquet (predictions)
    and <strategy>.safetensors (the refit model)."""
    return strategies_root(dataset) / backbone


def strategy_fits(compare: list[str], encoder: str, language: bool) -> list[tuple[str, str, str | None]]:
    """(name, strategy, text encoder or None) of every strategy fuse_strategies fits besides late:
    a language strategy S twice, on `encoder`'s embeddings (S) and its random twin's (S_random),
    where the dataset's instructions tell something apart (`language`); skipped otherwise."""
    fits = [(s, s, None) for s in compare if s != "late" and s not in LANGUAGE_STRATEGIES]
    if language:
        fits += [(s + suffix, s, encoder + suffix) for s in compare if s in LANGUAGE_STRATEGIES
                 for suffix in ("", TEXT_RANDOM_SUFFIX)]
    return fits


def strategy_file(strategy: str, suffix: str = ".parquet") -> str:
    """A strategy's file in its backbone's folder: predictions (.parquet) or the refit model."""
    return f"{strategy}{suffix}"


def strategy_curves_root(dataset: str) -> Path:
    return DVCLIVE / dataset / "strategies"


def strategy_curves_dir(dataset: str, backbone: str) -> Path:
    return strategy_curves_root(dataset) / backbone


def headline_dir(dataset: str) -> Path:
    return MODELS / dataset / "headline"


def kind_curves_dir(dataset: str, kind: str) -> Path:
    """The training curves of every model of one kind (image, fusion) of a dataset."""
    return DVCLIVE / dataset / kind


def curves_dir(dataset: str, model: str) -> Path:
    return kind_curves_dir(dataset, _kind(model)) / model


def plots_dir(dataset: str) -> Path:
    return PLOTS / dataset


def episodes_plot_path(dataset: str) -> Path:
    """fetch's contact sheet of the episodes."""
    return plots_dir(dataset) / "episodes.png"


def figure_path(dataset: str, group: str) -> Path:
    return plots_dir(dataset) / FIGURES[group]


def language_plot_path(dataset: str) -> Path:
    """What language buys: the paired differences with and without the instruction."""
    return plots_dir(dataset) / "fig6_language.png"


def headline_scatter_paths(dataset: str) -> tuple[Path, Path]:
    """The headline's predicted vs actual actions: the figure and its data (a DVC plot)."""
    return plots_dir(dataset) / "headline_pred_vs_actual.png", plots_dir(dataset) / "headline_pred_vs_actual.csv"


def explain_path(dataset: str) -> Path:
    """One file per dataset, so that the DVC matrix's stages never write the same output."""
    return METRICS / "explain" / f"{dataset}.json"


def explain_plot_paths(dataset: str) -> dict[str, Path]:
    return {k: plots_dir(dataset) / f"explain_{k}.png" for k in ("modalities", "state", "saliency")}


def rollouts_path(dataset: str) -> Path:
    return METRICS / "rollouts" / f"{dataset}.json"


def baseline_rollouts_path(dataset: str) -> Path:
    """The baseline policies' per-episode rollouts (rollout_baselines@D), which rollout@D pairs
    with the headline's."""
    return DATA / "rollouts" / dataset / "baselines.json"


def rollouts_plot_path(dataset: str) -> Path:
    return plots_dir(dataset) / "rollouts.png"


def timing_path(stage: str) -> Path:
    """Wall times and throughput of one stage run: kept out of cached outputs so that a re-run
    with identical results gives identical hashes."""
    return METRICS / "timing" / f"{stage}.json"
