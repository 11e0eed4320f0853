"""train_spatial@D: the spatial variant of the image model (dmlram.models.spatial): the frozen
backbone's (spatial.backbone; the headline's in the default) mid-level maps of every frame, then a 1x1
convolution, a spatial softmax and an MLP with the state features, `seeds` times, each replicate
fitted on the train episodes with early stopping on val and predicting every row (nothing stacks
on it: no cross-fit); where the dataset's instructions vary also `spatial_language` (FiLM on the
keypoint maps from `language.encoder`'s embedding). Replicate 0 of each is saved for the closed loop."""

import numpy as np
import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.params import replicate_seed
from dmlram.data.contract import read_index
from dmlram.data.preds import write_preds
from dmlram.data.windows import read_windows
from dmlram.features.maps import MapEmbedder
from dmlram.models.crossfit import CrossFitResult
from dmlram.models.end_to_end import with_language_twin
from dmlram.models.spatial import Maps, SpatialModel, dataset_maps
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, hp, b = args.dataset, params.spatial, params.spatial.backbone
    embedder = MapEmbedder(b, params.image.weights_for(b), read_index(layout.raw_dir(d))["image_shape"][:2], params.seed)
    maps = Maps(dataset_maps(layout.raw_dir(d), embedder))
    windows = read_windows(layout.windows_dir(d))
    train, val = np.flatnonzero(windows.mask("train")), np.flatnonzero(windows.mask("val"))
    rows = np.arange(len(windows))
    # where the instructions vary, the language-conditioned twin too
    models = with_language_twin(layout.SPATIAL, layout.SPATIAL_LANGUAGE, layout.language_dir(d), params.language.encoder,
                                windows.frame_rows)
    with atomic_path(layout.spatial_dir(d), is_dir=True) as out:
        epochs = {}
        for name, language in models.items():
            fits = []
            for r in range(params.seeds):  # in turn: each fit uses both cores' threads on the maps
                model = SpatialModel(maps, windows, hp, language[0] if language else None)
                fitted = model.fit(train, val, replicate_seed(params.seed, r))
                fits.append((fitted, model.predict(fitted, rows)))
                epochs[f"{name}/{r}"] = len(fitted.history)
            first = fits[0][0]
            info = {"model": name, "dataset": d, "spatial": hp.model_dump(), "maps": embedder.describe(),
                    "trained_on": "the train episodes (no cross-fit)", **({"text_encoder": language[1]} if language else {}),
                    "refit": first.summary(), "refit_replicates": [f.summary() for f, _ in fits]}
            first.model.save(out / layout.model_path(d, name).name, info)
            log_curves(layout.curves_dir(d, name), first, f"{d}/{name}")
            results = [CrossFitResult(preds, np.full(len(rows), -1, np.int32), f.summary(), {}) for f, preds in fits]
            write_preds(out / layout.preds_path(d, name).name, windows, results, info)
    timing.record(models=list(models), replicates=params.seeds, frames=len(maps.maps), map_shape=list(embedder.shape),
                  epochs=epochs, threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
