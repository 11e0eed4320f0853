"""A block of a Markdown page written by a tool, between two markers, rewritten or checked."""

import argparse
import sys
from collections.abc import Callable
from pathlib import Path


def replaced(text: str, start: str, end: str, content: str, page: Path) -> str:
    if start not in text or end not in text:
        raise SystemExit(f"{page}: the markers {start} ... {end} are missing; put them where the block goes")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{content}\n{end}{tail}"


def main(doc: str, page: Path, start: str, end: str, make: Callable[[], str], tool: str) -> int:
    """The command line of such a tool: rewrite the block, or with --check exit 1 if it is stale."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="only check that the block is up to date")
    args = parser.parse_args()
    text = page.read_text()
    want = replaced(text, start, end, make(), page)
    if args.check:
        if want != text:
            print(f"{page}: the block {start} is stale; run `python {tool}`", file=sys.stderr)
            return 1
        return 0
    page.write_text(want)
    return 0
