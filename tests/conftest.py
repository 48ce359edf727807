"""Test configuration: make `stlrob` importable, register hypothesis profiles.

* An installed (built) stlrob is used as is.  Otherwise python/ is put on sys.path.
* If `import stlrob` fails only because the compiled module stlrob._core is not built,
  a stand-in `stlrob` package holding just the pure-Python parts (ast, parser, parse,
  STLSyntaxError) is registered, so that the parser tests and the reference self-tests
  run from a bare checkout; tests/test_semantics.py then skips with the import error as
  the reason (pytest -ra lists it).
* Hypothesis profiles: `default`, `ci` (more examples), `quick` (10 examples); choose one
  with --hypothesis-profile=NAME or HYPOTHESIS_PROFILE=NAME.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
SOURCE = ROOT / "python"

if importlib.util.find_spec("stlrob") is None:
    sys.path.insert(0, str(SOURCE))
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

ENGINE_IMPORT_ERROR = None
try:
    import stlrob  # noqa: F401
except ImportError as err:
    if "_core" not in str(err):
        raise
    ENGINE_IMPORT_ERROR = str(err)
    for name in [m for m in sys.modules if m == "stlrob" or m.startswith("stlrob.")]:
        del sys.modules[name]
    spec = importlib.util.find_spec("stlrob")
    package = types.ModuleType("stlrob", "stand-in for stlrob without its compiled module")
    package.__path__ = list(spec.submodule_search_locations)
    package.__file__ = spec.origin
    package.__spec__ = spec  # importlib.resources finds stl.lark through it
    package.ENGINE_IMPORT_ERROR = ENGINE_IMPORT_ERROR
    sys.modules["stlrob"] = package
    package.ast = importlib.import_module("stlrob.ast")
    package.parser = importlib.import_module("stlrob.parser")
    package.Formula = package.ast.Formula
    package.parse = package.parser.parse
    package.STLSyntaxError = package.parser.STLSyntaxError

from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "default",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
)
settings.register_profile("ci", parent=settings.get_profile("default"), max_examples=500)
settings.register_profile("quick", parent=settings.get_profile("default"), max_examples=10)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
