"""featurize@D-B: embed every frame of data/raw/<D>/steps.parquet with backbone B."""

from dmlram import layout
from dmlram.cli import stage_main, stage_setup
from dmlram.embedder import Embedder, featurize


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    img = params.image
    embedder = Embedder(args.backbone, img.weights, img.input_size_for(args.backbone), img.precision, img.device,
                        params.seed)
    featurize(layout.steps_path(args.dataset), layout.features_path(args.dataset, args.backbone), embedder,
              batch_size=img.batch_size, compile=img.compile)


if __name__ == "__main__":
    main()
