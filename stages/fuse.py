"""fuse@D: the late-fusion CNN over image-B and state-R predictions, for every compared pair (B, R).

One process fits every pair: each fit takes about a second and a half here, less than a process
importing torch (one fuse stage per pair spent ~5 s of its ~6 s before its first epoch); the
pairs are fitted in forked workers, one per core (`fork_map`). A pair is trained exactly as
alone (same seed, one thread), so its files do not depend on the others.
"""

import time

import torch

from dmlram.core import layout, timing
from dmlram.core.arrow import from_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.windows import read_window_columns, read_window_index
from dmlram.models.crossfit import crossfit, read_preds, write_preds
from dmlram.models.fusion import FusionModel
from dmlram.models.parallel import available_cpus, fork_map
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # The model is tiny: one thread is as fast, and two made runs differ in the last bits, which
    # early stopping then amplified (up to 0.01 in test MSE between identical runs).
    torch.set_num_threads(1)
    # late fusion reads predictions only: it holds them, the rows' targets and their index (a WindowIndex)
    index = read_window_index(layout.windows_dir(d))
    target = from_fixed_list(read_window_columns(layout.windows_dir(d), ["target"])["target"])
    image = {b: read_preds(layout.preds_path(d, layout.image_model(b)), index) for b in params.image.compare}
    state = {r: read_preds(layout.preds_path(d, layout.state_model(r)), index)[0] for r in params.state.compare}

    def fit_pair(pair: tuple[str, str]) -> float:
        b, r = pair
        (image_pred, image_info), state_pred = image[b], state[r]
        start = time.perf_counter()
        name = layout.fusion_model(b, r)
        model = FusionModel(image_pred, state_pred, target, params.fusion)
        result = crossfit(index, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
        info = {"model": name, "dataset": d, "inputs": [layout.image_model(b), layout.state_model(r)],
                "trained_on": "out-of-fold predictions of the train episodes", "features": image_info["features"],
                "fusion": params.fusion.model_dump(), "refit": result.final.summary()}
        write_preds(out / layout.preds_path(d, name).name, index, result, info)
        result.final.model.save(out / layout.model_path(d, name).name, info)
        log_curves(layout.curves_dir(d, name), result.final, f"{d}/{name}")
        return round(time.perf_counter() - start, 3)

    pairs = [(b, r) for b in image for r in state]
    with atomic_path(layout.fusion_dir(d), is_dir=True) as out:  # all pairs appear together or not at all
        seconds = {layout.pair(b, r): s for (b, r), s in zip(pairs, fork_map(fit_pair, pairs))}
    timing.record(pairs=len(seconds), pair_s=seconds, workers=min(len(pairs), available_cpus()))


if __name__ == "__main__":
    main()
