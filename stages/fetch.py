"""fetch@D: write data/raw/<D>/steps.parquet and meta.json from the dataset's source."""

import logging
import os

from dmlram import layout
from dmlram.cli import stage_main, stage_setup
from dmlram.contract import write_episodes
from dmlram.plots import contact_sheet
from dmlram.progress import progress
from dmlram.sources import open_source

log = logging.getLogger("fetch")


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    cfg = params.dataset(args.dataset)
    source = open_source(args.dataset, cfg, workers=os.cpu_count() or 1)  # checks input before work
    out = layout.raw_dir(args.dataset)
    log.info("%s: %s source, up to %d episodes -> %s", args.dataset, cfg.source, source.total, out)
    with progress(source.episodes(), total=source.total, desc=f"fetch {args.dataset}", unit="ep") as episodes:
        meta = write_episodes(out, source.meta, episodes, params.data.on_bad_episode)
    log.info("%s: kept %d episodes (%d steps), dropped %d", args.dataset, meta["episodes"], meta["steps"], len(meta["dropped"]))
    contact_sheet(layout.steps_path(args.dataset), meta, layout.plots_dir(args.dataset) / "episodes.png")


if __name__ == "__main__":
    main()
