"""window@D: episode splits, folds and per-step windows -> data/windows/<D>/."""

import logging

from dmlram import layout
from dmlram.cli import stage_main, stage_setup
from dmlram.contract import read_steps
from dmlram.windows import build_windows, write_windows

log = logging.getLogger("window")


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    steps, meta = read_steps(layout.raw_dir(args.dataset))
    windows = build_windows(steps, meta, params.window, params.seed)
    write_windows(layout.windows_dir(args.dataset), windows)
    log.info("%s: %s episodes, %s rows per split", args.dataset,
             windows.norm["episodes_per_split"], windows.norm["rows_per_split"])


if __name__ == "__main__":
    main()
