"""embed_language@D: each distinct instruction of data/raw/<D>/ (and, for a sim dataset, every
instruction its scene can give) embedded once with `language.encoder` and with its random-weight
twin (the ablation) into data/language/<D>/ (dmlram.data.language). A dataset whose instructions tell nothing apart (none, or one for every
episode: sim_kuka, OXE kuka) gets only a line saying so, and no encoder is loaded."""

import numpy as np

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.contract import read_steps
from dmlram.data.language import write_embeddings, write_ids
from dmlram.features.text import RANDOM_SUFFIX, encoder_spec
from dmlram.sources.tasks import instruction_vocabulary


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, encoder = args.dataset, params.language.encoder
    encoder_spec(encoder)  # a name the registry knows, before any work
    steps, meta = read_steps(layout.raw_dir(d), ["instruction"])  # validated parts, the instructions only
    summary = meta.get("instructions", {})
    texts = steps["instruction"].to_pylist()
    said = sorted(set(texts))
    cfg = params.dataset(d)
    # a sim scene's every instruction too: its closed loop then looks fresh conditions' ones up
    distinct = sorted(set(said) | set(instruction_vocabulary(cfg.scene) if cfg.source == "sim" else ()))
    with atomic_path(layout.language_dir(d), is_dir=True) as out:
        if len([t for t in said if t.strip()]) < 2:
            layout.write_not_run(out, f"{d}: {summary.get('note', 'fewer than two distinct instructions')}")
            timing.record(instructions=len(said), encoders=0)
            return
        from dmlram.features.text import TextEncoder

        ids = {t: i for i, t in enumerate(distinct)}
        write_ids(out, np.array([ids[t] for t in texts]))
        for name in (encoder, encoder + RANDOM_SUFFIX):
            model = TextEncoder(name, seed=params.seed)
            write_embeddings(out, name, distinct, model.embed(distinct), model.describe())
    timing.record(instructions=len(said), embedded=len(distinct), encoders=2)


if __name__ == "__main__":
    main()
