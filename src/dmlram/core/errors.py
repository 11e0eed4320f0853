"""Errors a user can fix; `dmlram.core.cli.stage_main` turns them into one line on stderr."""

from __future__ import annotations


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
