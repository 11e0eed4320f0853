"""The figure plumbing every stage that draws shares: pyplot on the Agg backend, imported on first
use, and an atomic PNG save."""

from __future__ import annotations

from dmlram.core.atomic import atomic_path


def pyplot():
    """matplotlib's pyplot on the Agg backend (no screen here or in CI), imported on first use so
    that importing this module costs a stage nothing until it draws."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path) -> None:
    """Write a figure as PNG atomically, then free it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    pyplot().close(fig)
