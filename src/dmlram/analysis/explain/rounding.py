"""Readable, stable JSON numbers: 6 significant digits (identical runs, identical files)."""

from __future__ import annotations

import numpy as np


def sig6(x) -> float:
    """A float rounded to 6 significant digits (readable JSON; identical runs, identical files)."""
    return float(f"{float(x):.6g}")


def sig6_list(values) -> list[float]:
    return [sig6(v) for v in np.asarray(values).ravel()]
