"""explain@D: what the headline pair relies on: test MSE with each input of the fusion occluded,
permutation importance of state groups, integrated-gradients saliency of the image model."""

from dmlram.cli import stage_main, stage_setup
from dmlram.explain import explain_headline


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    explain_headline(args.dataset, backbone=params.image.backbone, regressor=params.state.regressor, seed=params.seed)


if __name__ == "__main__":
    main()
