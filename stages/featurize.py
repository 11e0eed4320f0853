"""featurize@D-B: embed every frame of data/raw/<D>/ with backbone B into data/features/<D>/<B>/
(in-process, or Ray Data on a cluster). A random twin (`<arch>_random`, the pretraining ablation)
is embedded once per training replicate, each with its own seeded random weights, into
`init-<r>/`: replicate r of its models reads initialisation r, so its intervals resample the
initialisations with the training seeds."""

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.cluster import engine_from_env
from dmlram.core.params import backbone_architecture, replicate_seed
from dmlram.features.featurize import EmbedJob, featurize


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    d, b = args.dataset, args.backbone
    img = params.image
    engine = engine_from_env()

    def job(seed: int) -> EmbedJob:
        return EmbedJob(b, img.weights_for(b), img.input_size_for(b), img.precision, img.device, seed,
                        batch_size=img.batch_size, compile=img.compile, feature_dtype=img.feature_dtype)

    if not backbone_architecture(b)[1]:
        featurize(layout.raw_dir(d), layout.features_dir(d, b), job(params.seed), engine=engine)
        return
    with atomic_path(layout.features_dir(d, b), is_dir=True) as out:  # every initialisation, or none
        embed_s = [featurize(layout.raw_dir(d), out / layout.init_dir(r), job(replicate_seed(params.seed, r)),
                             engine=engine)["embed_s"] for r in range(params.seeds)]
    timing.record(initialisations=params.seeds, embed_s=round(sum(embed_s), 3), embed_s_per_init=embed_s)


if __name__ == "__main__":
    main()
