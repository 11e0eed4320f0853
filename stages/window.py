"""window@D: episode splits, folds and per-step windows -> data/windows/<D>/ (part by part)."""

import logging

from dmlram.core import layout
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.windows import window_dataset

log = logging.getLogger("window")


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    norm = window_dataset(layout.raw_dir(args.dataset), layout.windows_dir(args.dataset), params.window, params.seed)
    log.info("%s: %s episodes, %s rows per split", args.dataset, norm["episodes_per_split"], norm["rows_per_split"])


if __name__ == "__main__":
    main()
