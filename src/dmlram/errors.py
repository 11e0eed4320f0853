"""Errors a user can fix, and the one place that turns them into a single line on stderr."""

from __future__ import annotations

import functools
import logging
import os
import sys
import traceback

DEBUG_ENV = "DMLRAM_DEBUG"


class DmlramError(Exception):
    """A problem with the user's input (params, data, weights) that they can fix."""


class ParamsError(DmlramError):
    pass


class ContractError(DmlramError):
    pass


class SourceError(DmlramError):
    pass


class WeightsError(DmlramError):
    pass


def stage_main(fn):
    """Run a stage entry point: user errors become one line and exit 2, bugs exit 1.

    Set DMLRAM_DEBUG=1 to see the full traceback of either.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
        try:
            from .atomic import sweep_stale

            sweep_stale()  # what a killed run left behind
            return fn(*args, **kwargs)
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
            print(
                f"internal error: {type(exc).__name__}: {exc} "
                f"(set {DEBUG_ENV}=1 for the traceback and report it)",
                file=sys.stderr,
            )
            sys.exit(1)

    return wrapper
