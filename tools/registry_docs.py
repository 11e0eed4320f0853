"""docs/design.md's registry tables, made from the registries themselves (the backbones of
dmlram.features.backbones.SPECS, the fusion strategies of dmlram.models.fusion.STRATEGIES, the
text encoders of dmlram.features.text.TEXT_ENCODERS), so
that the page lists exactly what params accept.

    python tools/registry_docs.py            # rewrite the tables in docs/design.md
    python tools/registry_docs.py --check    # exit 1 if they differ (tests run this)
"""

import sys
from pathlib import Path

import generated_block

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "design.md"
START, END = "<!-- registries: tools/registry_docs.py -->", "<!-- /registries -->"


def tables() -> str:
    from dmlram.features.backbones import SPECS
    from dmlram.features.text import TEXT_ENCODERS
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
    lines += ["", "| text encoder (`language.encoder`) | weights | dim | sha256 of the weights (checked before use) |",
              "|---|---|---|---|"]
    for name, t in TEXT_ENCODERS.items():
        lines.append(f"| `{name}` (and `{name}_random`) | {t.source}: `{t.weights_file}` in `{t.archive}` | {t.dim} | `{t.sha256}` |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(generated_block.main(__doc__, PAGE, START, END, tables, "tools/registry_docs.py"))
