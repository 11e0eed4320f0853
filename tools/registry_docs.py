"""docs/design.md's registry tables, made from the registries themselves (the backbones of
dmlram.features.backbones.SPECS, the fusion strategies of dmlram.models.fusion.STRATEGIES), so
that the page lists exactly what params accept.

    python tools/registry_docs.py            # rewrite the tables in docs/design.md
    python tools/registry_docs.py --check    # exit 1 if they differ (tests run this)
"""

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "design.md"
START, END = "<!-- registries: tools/registry_docs.py -->", "<!-- /registries -->"


def tables() -> str:
    from dmlram.features.backbones import SPECS
    from dmlram.models.fusion import STRATEGIES

    lines = ["| backbone (`image.compare`) | library, builder | embedding | ImageNet weights |",
             "|---|---|---|---|"]
    for name, s in SPECS.items():
        weights = (f"bundled in the wheel `{s.bundled.package}` (`{s.bundled.file}`)" if s.bundled is not None
                   else f"`{Path(s.weights.url).name}` in torch's cache, or downloaded; offline `auto` falls back to random")
        lines.append(f"| `{name}` (and `{name}_random`) | {s.library} `{s.build.__name__}` | {s.layer}; dim {s.dim} | {weights} |")
    lines += ["", "| fusion strategy (`fusion.compare`) | class | needs | reads the regressor's predictions |", "|---|---|---|---|"]
    for name, cls in STRATEGIES.items():
        lines.append(f"| `{name}` | `{cls.__name__}` | {', '.join(cls.needs)} | {'yes' if cls.uses_regressor else 'no'} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = PAGE.read_text()
    if START not in text or END not in text:
        print(f"{PAGE}: no {START} ... {END} block", file=sys.stderr)
        return 1
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{START}\n{tables()}\n{END}{tail}"
    if args.check:
        if new != text:
            print(f"{PAGE}: the registry tables are stale; run python tools/registry_docs.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
