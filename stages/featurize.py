"""featurize@D-B: embed every frame of data/raw/<D>/steps.parquet with backbone B."""

import argparse
from pathlib import Path

import torch

from dmlram.errors import stage_main
from dmlram.features import Embedder, featurize
from dmlram.params import load_params


@stage_main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset")
    parser.add_argument("backbone")
    args = parser.parse_args()
    params = load_params()
    img = params.image
    torch.set_num_threads(max(1, torch.get_num_threads()))
    embedder = Embedder(args.backbone, img.weights, img.input_size, img.precision, img.device, params.seed)
    featurize(Path("data/raw") / args.dataset / "steps.parquet",
              Path("data/features") / args.dataset / f"{args.backbone}.parquet", embedder, img.batch_size)


if __name__ == "__main__":
    main()
