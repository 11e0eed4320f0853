"""train_end_to_end@D: the end-to-end baseline (dmlram.models.end_to_end: a CNN over frames
t-2..t and an MLP over the state window, trained from pixels), `seeds` times, each replicate
fitted on the train episodes with early stopping on val (nothing stacks on it: no cross-fit),
predicting every row; where the dataset's instructions vary (data/language/<D>/ has embeddings),
also its language-conditioned twin `end_to_end_language` (FiLM from `language.encoder`'s
embedding). Replicate 0 of each is saved for the closed loop. With end_to_end.enabled false it
writes only a line saying so (evaluate and rollout then leave it out, and say why)."""

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_text
from dmlram.core.cli import stage_main, stage_setup


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, hp = args.dataset, params.end_to_end
    if not hp.enabled:
        with atomic_path(layout.end_to_end_dir(d), is_dir=True) as out:
            layout.write_not_run(out, "end_to_end.enabled is false", enable="dvc exp run -S end_to_end.enabled=true")
        # DVC expects the curves folder either way, and git stores no empty folder (a fresh clone's
        # `dvc status` would call it deleted): an empty curve, which `dvc plots show` draws as no epochs
        write_text(layout.curves_dir(d, layout.END_TO_END) / "plots" / "custom" / "loss.json", "[]\n")
        return
    train(d, params)


def train(d: str, params) -> None:
    # imported here: switched off, the stage costs its check, not torch's import (~2.5 s on 2 cores)
    import torch

    from dmlram.core.parallel import available_cpus
    from dmlram.data.windows import read_windows
    from dmlram.models.crossfit import refit_replicates, save_refits
    from dmlram.models.end_to_end import EndToEndModel, Pixels, with_language_twin

    hp = params.end_to_end
    torch.set_num_threads(1)  # one fit per core (parallel_map), each bitwise reproducible
    # in memory, as the pixels are (the sims: a few MB): an epoch visits the train rows in any order
    windows = read_windows(layout.windows_dir(d))
    pixels = Pixels(layout.raw_dir(d), hp.image_size)
    # where the instructions vary, the language-conditioned twin too
    models = with_language_twin(layout.END_TO_END, layout.END_TO_END_LANGUAGE, layout.language_dir(d), params.language.encoder,
                                windows.frame_rows)

    def kind(name: str):  # the language twin reads the instruction, the other none
        return lambda: EndToEndModel(pixels, windows, hp, models[name][0] if models[name] else None)

    with atomic_path(layout.end_to_end_dir(d), is_dir=True) as out:
        fits, seconds = refit_replicates({name: kind(name) for name in models}, windows, seed=params.seed, seeds=params.seeds,
                                label=d)
        for name, language in models.items():
            info = {"model": name, "dataset": d, "end_to_end": hp.model_dump(), "trained_on": "the train episodes (no cross-fit)",
                    **({"text_encoder": language[1]} if language else {})}
            save_refits(out, d, name, windows, fits[name], info)
    timing.record(models=list(models), replicates=params.seeds, model_s=seconds, frames=len(pixels.frames),
                  workers=min(len(models) * params.seeds, available_cpus()),
                  epochs={f"{n}/{r}": len(x.final.history) for n, xs in fits.items() for r, x in enumerate(xs)})


if __name__ == "__main__":
    main()
