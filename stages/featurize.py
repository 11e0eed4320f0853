"""featurize@D-B: embed every frame of data/raw/<D>/ with backbone B into data/features/<D>/<B>/ (in-process, or Ray Data on a cluster)."""

from dmlram.core import layout
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.cluster import engine_from_env
from dmlram.features.featurize import EmbedJob, featurize


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    img = params.image
    engine = engine_from_env()
    job = EmbedJob(args.backbone, img.weights, img.input_size_for(args.backbone), img.precision, img.device, params.seed,
                   batch_size=img.batch_size, compile=img.compile, feature_dtype=img.feature_dtype)
    featurize(layout.raw_dir(args.dataset), layout.features_dir(args.dataset, args.backbone), job, engine=engine)


if __name__ == "__main__":
    main()
