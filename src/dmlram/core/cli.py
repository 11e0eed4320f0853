"""What every stage script shares: one-line errors, and its matrix arguments checked against params."""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
import traceback

from dmlram.core import timing
from dmlram.core.errors import DmlramError, ParamsError
from dmlram.core.params import BACKBONES, REGRESSORS, Params, load_params

DEBUG_ENV = "DMLRAM_DEBUG"


def stage_main(fn):
    """Run a stage entry point: user errors become one line and exit 2, bugs exit 1 with their
    traceback kept in a file (TRACEBACK_DIR) whose path the line gives, so a long run that hit a
    bug need not be repeated to report it.

    Set DMLRAM_DEBUG=1 to see the full traceback of either on the terminal.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
        try:
            from dmlram.core.atomic import sweep_stale  # noqa: PLC0415

            sweep_stale()  # what a killed run left behind
            result = fn(*args, **kwargs)
            timing.write()
            return result
        except DmlramError as exc:
            if debug:
                traceback.print_exc()
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            sys.exit(130)
        except Exception as exc:  # a bug, not bad input: still one line unless debugging
            if debug:
                raise
            kept = keep_traceback(exc)
            print(f"internal error: {type(exc).__name__}: {exc} (traceback in {kept}; please report it with that file)",
                  file=sys.stderr)
            sys.exit(1)

    return wrapper


TRACEBACK_DIR = "logs"  # beside params.yaml; git ignores it


def keep_traceback(exc: BaseException) -> str:
    """Write exc's traceback to logs/<stage>-<UTC time>.txt; returns its path (or, where that
    folder cannot be written, says so)."""
    import re
    import time
    from pathlib import Path

    stage = re.sub(r"[^\w@.+-]", "_", timing.stage_name())  # one file name whatever the arguments hold
    path = Path(TRACEBACK_DIR) / f"{stage}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{os.getpid()}.txt"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(traceback.format_exception(exc)))
    except OSError as err:
        return f"nowhere: {path} could not be written ({err}); set {DEBUG_ENV}=1 to print it"
    return str(path.resolve())


def stage_setup(doc: str, *names: str) -> tuple[argparse.Namespace, Params]:
    """Parse a stage's matrix arguments (any of dataset, backbone, regressor), load params.yaml
    and check that each argument names something params defines."""
    parser = argparse.ArgumentParser(description=doc)
    for name in names:
        parser.add_argument(name)
    args = parser.parse_args()
    params = load_params()
    if "dataset" in names:
        params.dataset(args.dataset)
    for name, allowed in (("backbone", BACKBONES), ("regressor", REGRESSORS)):
        if name in names and getattr(args, name) not in allowed:
            raise ParamsError(f"{name} {getattr(args, name)!r}: expected one of {', '.join(allowed)}")
    timing.mark_startup_done()
    return args, params
