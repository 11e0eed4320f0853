"""explain@D: what the headline pair relies on: test MSE with each input of the fusion occluded,
permutation importance of state groups, integrated-gradients saliency of the image model."""

from dmlram.analysis.explain.headline import explain_headline
from dmlram.core import layout, timing
from dmlram.core.cli import stage_main, stage_setup


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, b, r = args.dataset, params.image.backbone, params.state.regressor
    preds = {"image": layout.preds_path(d, layout.image_model(b)), "state": layout.preds_path(d, layout.state_model(r)),
             "fusion": layout.preds_path(d, layout.fusion_model(b, r))}
    _, seconds = explain_headline(
        d, backbone=b, regressor=r, seed=params.seed, headline_dir=layout.headline_dir(d), windows_dir=layout.windows_dir(d),
        raw_dir=layout.raw_dir(d), preds=preds, out_json=layout.explain_path(d), out_plots=layout.explain_plot_paths(d))
    timing.record(**seconds)


if __name__ == "__main__":
    main()
