"""fetch@D: write data/raw/<D>/ (Parquet parts and meta.json) from the dataset's source, one task per part (local or Ray)."""

import logging

from dmlram.core import layout
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.cluster import engine_from_env
from dmlram.sources.contact_sheet import contact_sheet
from dmlram.sources.fetch import fetch_dataset

log = logging.getLogger("fetch")


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    out = layout.raw_dir(args.dataset)
    meta = fetch_dataset(args.dataset, params.dataset(args.dataset), out, params.data.on_bad_episode,
                         engine=engine_from_env())
    log.info("%s: kept %d episodes (%d steps) in %d part(s), dropped %d", args.dataset, meta["episodes"], meta["steps"],
             len(meta["parts"]), len(meta["dropped"]))
    contact_sheet(out, meta, layout.episodes_plot_path(args.dataset))


if __name__ == "__main__":
    main()
