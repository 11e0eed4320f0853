"""tqdm progress bars that do not flood logs: redrawn every 10 s when stderr is not a terminal."""

import sys

from tqdm import tqdm


def progress(iterable=None, **kwargs):
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", 10.0)
    return tqdm(iterable, **kwargs)
