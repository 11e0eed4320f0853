"""window@D: episode splits, folds and per-step windows -> data/windows/<D>/."""

import argparse
import logging
from pathlib import Path

from dmlram.contract import read_steps
from dmlram.errors import stage_main
from dmlram.params import load_params
from dmlram.windows import build_windows, write_windows

log = logging.getLogger("window")


@stage_main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset")
    args = parser.parse_args()
    params = load_params()
    steps, meta = read_steps(Path("data/raw") / args.dataset / "steps.parquet")
    windows = build_windows(steps, meta, params.window, params.seed)
    write_windows(Path("data/windows") / args.dataset, windows)
    log.info("%s: %s episodes, %s rows per split", args.dataset,
             windows.norm["episodes_per_split"], windows.norm["rows_per_split"])


if __name__ == "__main__":
    main()
