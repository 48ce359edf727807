"""The package's layering: data -> algos -> train -> evaluate -> experiments -> cli, with no
import cycle, and the models never import an environment."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import sdt

ROOT = Path(sdt.__file__).parent
# A module may import modules of its own layer or of lower layers only.
LAYERS = {"errors": 0, "config": 0, "io": 0, "scales": 0, "data": 1, "algos": 2, "train": 3, "evaluate": 4,
          "experiments": 5, "cli": 6}


def _name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path):
    """Every sdt module imported anywhere in the file (functions included)."""
    me = _name(path)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            if base.startswith("sdt"):
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    yield full if (ROOT.parent / Path(*full.split("."))).with_suffix(".py").exists() else base
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("sdt"))


GRAPH = {_name(p): set(_imports(p)) - {_name(p)} for p in ROOT.rglob("*.py")}


def _layer(module: str) -> int:
    return LAYERS[module.split(".")[1]] if "." in module else 0


def test_imports_follow_the_stages():
    bad = [(m, d) for m, deps in GRAPH.items() for d in deps if _layer(d) > _layer(m)]
    assert bad == []


def test_no_import_cycle():
    state = {}

    def visit(m, stack):
        if state.get(m) == "done":
            return
        assert state.get(m) != "open", f"import cycle: {' -> '.join(stack + [m])}"
        state[m] = "open"
        for d in GRAPH.get(m, ()):
            visit(d, stack + [m])
        state[m] = "done"

    for m in GRAPH:
        visit(m, [])


def _loaded_after(statement: str) -> set:
    code = f"import sys, json; {statement}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return {m.split(".")[0] for m in json.loads(out)}


def test_models_never_import_an_environment():
    loaded = _loaded_after("import sdt.algos.registry, sdt.train")
    assert not loaded & {"gymnasium", "pybullet", "bullet_safety_gym"}


def test_stlrob_imports_neither_sdt_nor_torch():
    assert not _loaded_after("import stlrob") & {"sdt", "torch"}
