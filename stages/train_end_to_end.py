"""train_end_to_end@D: the end-to-end baseline (dmlram.models.end_to_end: a CNN over frames
t-2..t and an MLP over the state window, trained from pixels), `seeds` times, each replicate
fitted on the train episodes with early stopping on val (nothing stacks on it: no cross-fit),
predicting every row; where the dataset's instructions vary (data/language/<D>/ has embeddings),
also its language-conditioned twin `end_to_end_language` (FiLM from `language.encoder`'s
embedding). Replicate 0 of each is saved for the closed loop. With end_to_end.enabled false it
writes only a line saying so (evaluate and rollout then leave it out, and say why)."""

import numpy as np
import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_json, write_text
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus, parallel_map
from dmlram.core.params import replicate_seed
from dmlram.data.preds import write_preds
from dmlram.data.windows import read_windows
from dmlram.models.crossfit import CrossFitResult
from dmlram.models.end_to_end import EndToEndModel, Pixels, with_language_twin
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, hp = args.dataset, params.end_to_end
    out_dir = layout.end_to_end_dir(d)
    if not hp.enabled:
        with atomic_path(out_dir, is_dir=True) as out:
            write_json(out / layout.NOT_RUN_FILE, {"reason": "end_to_end.enabled is false",
                                                   "enable": "dvc exp run -S end_to_end.enabled=true"})
        # DVC expects the curves folder either way, and git stores no empty folder (a fresh clone's
        # `dvc status` would call it deleted): an empty curve, which `dvc plots show` draws as no epochs
        write_text(layout.curves_dir(d, layout.END_TO_END) / "plots" / "custom" / "loss.json", "[]\n")
        return
    torch.set_num_threads(1)  # one fit per core (parallel_map), each bitwise reproducible
    # in memory, as the pixels are (the sims: a few MB): an epoch visits the train rows in any order
    windows = read_windows(layout.windows_dir(d))
    pixels = Pixels(layout.raw_dir(d), hp.image_size)
    train, val = np.flatnonzero(windows.mask("train")), np.flatnonzero(windows.mask("val"))
    rows = np.arange(len(windows))
    # where the instructions vary, the language-conditioned twin too
    models = with_language_twin(layout.END_TO_END, layout.END_TO_END_LANGUAGE, layout.language_dir(d), params.language.encoder,
                                windows.frame_rows)

    def fit_replicate(job):
        name, replicate = job
        instruction = models[name][0] if models[name] else None
        model = EndToEndModel(pixels, windows, hp, instruction)
        fitted = model.fit(train, val, replicate_seed(params.seed, replicate))
        return fitted, model.predict(fitted, rows)

    jobs = [(name, r) for name in models for r in range(params.seeds)]
    with atomic_path(out_dir, is_dir=True) as out:
        fits = dict(zip(jobs, parallel_map(fit_replicate, jobs)))
        for name, language in models.items():
            mine = [fits[(name, r)] for r in range(params.seeds)]
            first = mine[0][0]
            info = {"model": name, "dataset": d, "end_to_end": hp.model_dump(), "trained_on": "the train episodes (no cross-fit)",
                    **({"text_encoder": language[1]} if language else {}),
                    "refit": first.summary(), "refit_replicates": [f.summary() for f, _ in mine]}
            first.model.save(out / layout.model_path(d, name).name, info)
            log_curves(layout.curves_dir(d, name), first, f"{d}/{name}")
            results = [CrossFitResult(preds, np.full(len(rows), -1, np.int32), f.summary(), {}) for f, preds in mine]
            write_preds(out / layout.preds_path(d, name).name, windows, results, info)
    timing.record(models=list(models), replicates=params.seeds, frames=len(pixels.frames),
                  workers=min(len(jobs), available_cpus()), epochs={f"{n}/{r}": len(f.history) for (n, r), (f, _) in fits.items()})


if __name__ == "__main__":
    main()
