"""featurize@D-B: embed every frame of data/raw/<D>/steps.parquet with backbone B."""

from pathlib import Path

import torch

from dmlram.cli import stage_main, stage_setup
from dmlram.features import Embedder, featurize


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    img = params.image
    torch.set_num_threads(max(1, torch.get_num_threads()))
    embedder = Embedder(args.backbone, img.weights, img.input_size, img.precision, img.device, params.seed)
    featurize(Path("data/raw") / args.dataset / "steps.parquet",
              Path("data/features") / args.dataset / f"{args.backbone}.parquet", embedder, img.batch_size)


if __name__ == "__main__":
    main()
