"""train_spatial@D: the spatial variant of the image model (dmlram.models.spatial): the frozen
backbone's (spatial.backbone; the headline's in the default) mid-level maps of every frame, then a 1x1
convolution, a spatial softmax and an MLP with the state features, `seeds` times, each replicate
fitted on the train episodes with early stopping on val and predicting every row (nothing stacks
on it: no cross-fit); where the dataset's instructions vary also `spatial_language` (FiLM on the
keypoint maps from `language.encoder`'s embedding). Replicate 0 of each is saved for the closed loop.

The maps (a part at a time) and then the (model, replicate) fits run in forked workers of one
thread each, one per core (`parallel_map`), as train_end_to_end's: on 2 cores two one-thread fits
ran ~1.3x the fits/s of one two-thread fit at a time, and the files no longer depend on the
number of cores."""

import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus
from dmlram.data.contract import read_index
from dmlram.data.windows import read_windows
from dmlram.features.maps import MapEmbedder
from dmlram.models.crossfit import refit_replicates, save_refits
from dmlram.models.end_to_end import with_language_twin
from dmlram.models.spatial import Maps, SpatialModel, dataset_maps


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, hp, b = args.dataset, params.spatial, params.spatial.backbone
    torch.set_num_threads(1)  # as in the workers: every map and fit on one thread, wherever it runs
    embedder = MapEmbedder(b, params.image.weights_for(b), read_index(layout.raw_dir(d))["image_shape"][:2], params.seed)
    maps = Maps(dataset_maps(layout.raw_dir(d), embedder))
    windows = read_windows(layout.windows_dir(d))
    # where the instructions vary, the language-conditioned twin too
    models = with_language_twin(layout.SPATIAL, layout.SPATIAL_LANGUAGE, layout.language_dir(d), params.language.encoder,
                                windows.frame_rows)

    def kind(name: str):  # the language twin reads the instruction, the other none
        return lambda: SpatialModel(maps, windows, hp, models[name][0] if models[name] else None)

    with atomic_path(layout.spatial_dir(d), is_dir=True) as out:
        fits, seconds = refit_replicates({name: kind(name) for name in models}, windows, seed=params.seed, seeds=params.seeds,
                                label=d)
        for name, language in models.items():
            info = {"model": name, "dataset": d, "spatial": hp.model_dump(), "maps": embedder.describe(),
                    "trained_on": "the train episodes (no cross-fit)", **({"text_encoder": language[1]} if language else {})}
            save_refits(out, d, name, windows, fits[name], info)
    timing.record(models=list(models), replicates=params.seeds, model_s=seconds, frames=len(maps.maps), map_shape=list(embedder.shape),
                  epochs={f"{n}/{r}": len(x.final.history) for n, xs in fits.items() for r, x in enumerate(xs)},
                  workers=min(len(models) * params.seeds, available_cpus()))


if __name__ == "__main__":
    main()
