"""dvc.yaml cannot go stale: every module a stage's script imports (transitively, imports inside
functions included) is covered by that stage's deps, so changing it re-runs the stage."""

import ast
import json
import os
import re
import subprocess
import sys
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


def script_of(cmd: str) -> Path:
    """The stage script a dvc.yaml command runs (`python stages/X.py ...`)."""
    return ROOT / next(word for word in cmd.split() if word.endswith(".py"))


def stage_scripts() -> dict[str, tuple[Path, list[str]]]:
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    out = {}
    for name, stage in stages.items():
        script = script_of(stage["cmd"])
        out[name] = (script, [d for d in stage.get("deps", []) if "${" not in d])
    return out


def test_the_closure_finds_imports_inside_functions():
    found = closure(ROOT / "stages" / "fetch.py")
    # open_source imports sim and rlds inside a function
    assert Path("src/dmlram/sources/sim.py") in found and Path("src/dmlram/sources/rlds.py") in found
    assert Path("src/dmlram/core/errors.py") in found and Path("src/dmlram/__init__.py") in found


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
    fetch = parse_yaml((ROOT / "dvc.yaml").read_text(), "dvc.yaml")["stages"]["fetch"]
    assert fetch["cmd"].startswith("python stages/fetch.py")


def test_every_command_is_its_stage_script_run_plainly():
    """`python stages/<stage>.py ARGS`, as DVC's own examples: no launcher in between."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name, stage in stages.items():
        words = stage["cmd"].split()
        assert words[:2] == ["python", f"stages/{name}.py"], (name, stage["cmd"])
        assert f"stages/{name}.py" in stage["deps"], name


# --- params: each stage's `params:` cover what its code reads --------------------------------------

def params_read(script: Path) -> set[str]:
    """The params keys a stage script reads: `params.a.b` chains (maximal; also through an alias
    `img = params.image`), a method of a params section as the fields it reads (`self.x`),
    `.model_dump()` as the object it dumps, and `params.dataset(d)` as data.<item>. A section
    handed whole to library code stays whole (`state`): dvc.yaml must then declare it, or the part
    of it the stage's matrix item selects (`state.${item.regressor}`)."""
    import inspect

    from dmlram.core.params import Params

    tree = ast.parse(script.read_text())

    def chain_of(node) -> list[str] | None:
        names = []
        while isinstance(node, ast.Attribute):
            names.append(node.attr)
            node = node.value
        if isinstance(node, ast.Name) and node.id == "params":
            return list(reversed(names))
        if isinstance(node, ast.Name) and node.id in aliases:
            return aliases[node.id] + list(reversed(names))
        return None

    aliases: dict[str, list[str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            chain = chain_of(node.value)
            if chain:
                aliases[node.targets[0].id] = chain
    # only whole expressions: not the `params.image` inside `params.image.compare`, nor an alias's value
    inner = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    inner |= {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Name)
              and n.targets[0].id in aliases}
    # an alias never read through (`buffer = params.image.buffer_parts`) is a read of its own
    bases = {n.value.id for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)}
    chains = {".".join(chain) for alias, chain in aliases.items() if alias not in bases}
    for node in ast.walk(tree):
        chain = chain_of(node) if isinstance(node, ast.Attribute) and id(node) not in inner else None
        if not chain:
            continue
        model = Params
        for i, part in enumerate(chain):
            fields = getattr(model, "model_fields", {})
            if part in fields:
                model = fields[part].annotation
                continue
            if part == "dataset" and i == 0:
                chain = ["data", "<item>"]
            elif part == "model_dump":
                chain = chain[:i]
            elif callable(getattr(model, part, None)):  # a section's method: the fields it reads
                source = inspect.getsource(getattr(model, part))
                read = {a.attr for a in ast.walk(ast.parse(inspect.cleandoc("\n" + source)))
                        if isinstance(a, ast.Attribute) and isinstance(a.value, ast.Name) and a.value.id == "self"}
                chains |= {".".join([*chain[:i], f]) for f in read if f in fields}
                chain = None
            break
        if chain:
            chains.add(".".join(chain))
    return {c for c in chains if not any(c.startswith(o + ".") for o in chains)}  # a whole read covers its parts


def declared_covers(key: str, declared: list[str]) -> bool:
    """`key` is covered by a declared entry equal to it or above it, or (a section handed on
    whole) by one that selects the matrix item's part of it; DVC's ${item.X} matches any name."""
    key_parts = key.split(".")
    for entry in declared:
        parts = re.sub(r"\$\{item\.\w+\}", "<item>", entry).split(".")
        if len(parts) <= len(key_parts) and all(p == k or p == "<item>" for p, k in zip(parts, key_parts)):
            return True
        if len(parts) == len(key_parts) + 1 and parts[:-1] == key_parts and parts[-1] == "<item>":
            return True
    return False


def test_params_reads_are_found():
    featurize = params_read(ROOT / "stages" / "featurize.py")
    assert {"image.weights", "image.input_size", "image.precision", "seed"} <= featurize
    assert "image.backbone" not in featurize and "image" not in featurize  # read field by field through `img`
    assert "fusion" in params_read(ROOT / "stages" / "fuse_strategies.py")  # handed on whole (and dumped)
    assert "image.buffer_parts" in params_read(ROOT / "stages" / "train_image.py")  # through `buffer = ...`
    assert "data.<item>" in params_read(ROOT / "stages" / "rollout.py")
    assert not declared_covers("image.precision", ["seed", "image.weights"])
    assert declared_covers("state.rf", ["state.${item.regressor}"]) and declared_covers("data.<item>", ["data.${item.dataset}"])
    assert declared_covers("state", ["state.${item.regressor}"]) and not declared_covers("state", ["state.compare"])


def test_every_stage_declares_the_params_its_code_reads():
    """A param a stage reads but does not declare would not re-run it when changed: its outputs
    would silently disagree with params.yaml."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    missing = {}
    for name, stage in stages.items():
        script = script_of(stage["cmd"])
        gaps = sorted(k for k in params_read(script) if not declared_covers(k, stage.get("params", [])))
        if gaps:
            missing[name] = gaps
    assert not missing, f"dvc.yaml params miss keys the stages read: {missing}"


def test_the_committed_dvc_lock_is_current_for_the_code():
    """dvc.lock records the code every committed output was made with: after an edit to a stage's
    code (a docstring included) the outputs must be re-made and the lock committed, or a user's
    `dvc repro` re-runs those stages and README's numbers may not be what the code gives. The data
    are not in this clone's cache; only code deps are compared."""
    dvc = [sys.executable, "-m", "dvc", "status", "--json"]
    proc = subprocess.run(dvc, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "DVC_NO_ANALYTICS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    stale = {}
    for stage, changes in json.loads(proc.stdout or "{}").items():
        for change in changes:
            if not isinstance(change, dict):
                continue
            code = [p for p, how in change.get("changed deps", {}).items()
                    if how == "modified" and p.startswith(("src/", "stages/"))]
            if code:
                stale[stage] = code
    assert not stale, f"dvc.lock is stale for {stale}: run `dvc repro` and commit dvc.lock with the outputs"
