"""dvc.yaml cannot go stale: every module a stage's script imports (transitively, imports inside
functions included) is covered by that stage's deps, so changing it re-runs the stage."""

import ast
from pathlib import Path

import yaml

from conftest import ROOT

SRC = ROOT / "src"


def module_file(module: str) -> Path | None:
    base = SRC / Path(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def imported_modules(path: Path, package: str) -> set[str]:
    """dmlram modules that `path` imports anywhere in its body; `package` is its own package."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "dmlram"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "dmlram":
                continue
            found.add(mod)
            # `from pkg import name` imports pkg.name when that is a module
            found |= {f"{mod}.{a.name}" for a in node.names if module_file(f"{mod}.{a.name}")}
    with_parents = set()
    for mod in found:
        parts = mod.split(".")
        with_parents |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
    return {m for m in with_parents if module_file(m)}


def closure(script: Path) -> set[Path]:
    seen: set[str] = set()
    todo = list(imported_modules(script, "stages"))
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        path = module_file(mod)
        package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        todo.extend(imported_modules(path, package) - seen)
    return {module_file(m).relative_to(ROOT) for m in seen}


def covered(path: Path, deps: list[str]) -> bool:
    return any(path == Path(d) or Path(d) in path.parents for d in deps)


def stage_scripts() -> dict[str, tuple[Path, list[str]]]:
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    out = {}
    for name, stage in stages.items():
        script = ROOT / stage["cmd"].split()[1]
        out[name] = (script, [d for d in stage.get("deps", []) if "${" not in d])
    return out


def test_the_closure_finds_imports_inside_functions():
    found = closure(ROOT / "stages" / "fetch.py")
    # open_source imports sim and rlds inside a function
    assert Path("src/dmlram/sources/sim.py") in found and Path("src/dmlram/sources/rlds.py") in found
    assert Path("src/dmlram/errors.py") in found and Path("src/dmlram/__init__.py") in found


def test_every_stage_lists_the_modules_its_script_imports():
    missing = {}
    for name, (script, deps) in stage_scripts().items():
        assert covered(script.relative_to(ROOT), deps), f"{name}: its script {script.name} is not a dep"
        gaps = sorted(str(p) for p in closure(script) if not covered(p, deps))
        if gaps:
            missing[name] = gaps
    assert not missing, f"dvc.yaml deps miss imported modules: {missing}"


def test_dvc_reads_yaml_with_ruamels_c_parser():
    """DVC loads dvc.yaml/dvc.lock with ruamel.yaml's safe loader several times per stage; since
    ruamel.yaml 0.19 the C parser is a separate package (pyproject lists it), and without it each
    stage of `dvc repro` paid ~1 s more here (README, "Speed on a small CPU")."""
    from dvc.utils.serialize._yaml import parse_yaml
    from ruamel.yaml import YAML
    from ruamel.yaml.main import CParser

    assert CParser is not None, "ruamel.yaml.clib is not installed: pip install -e . (pyproject.toml lists it)"
    assert YAML(typ="safe").Parser is CParser  # the loader parse_yaml builds
    assert parse_yaml((ROOT / "dvc.yaml").read_text(), "dvc.yaml")["stages"]["fetch"]["cmd"].startswith("python stages/fetch.py")
