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


def main(doc: str, page: Path, start: str, end: str, make: Callable[[], str], tool: str,
         more: list[tuple[str, str, Callable[[], str]]] = ()) -> int:
    """The command line of such a tool: rewrite the block (and the `more` blocks: (start, end,
    make) each), or with --check exit 1 if one is stale."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="only check that the block is up to date")
    args = parser.parse_args()
    text = want = page.read_text()
    for block_start, block_end, block_make in [(start, end, make), *more]:
        before = want
        want = replaced(want, block_start, block_end, block_make(), page)
        if args.check and want != before:
            print(f"{page}: the block {block_start} is stale; run `python {tool}`", file=sys.stderr)
            return 1
    if not args.check and want != text:
        page.write_text(want)
    return 0
