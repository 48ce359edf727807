#!/usr/bin/env bash
# Build the C++ core with AddressSanitizer + UBSan and run the stlrob tests against it.
#   tools/sanitize.sh [pytest args...]      (default: the stlrob tests below)
# tests/test_hostile.py drives the online monitor after failed pushes (NaN samples, a NaN
# in the middle of a step, reset), batch lengths that overflow int64, windows far longer
# than the trace and deep formulas through the sanitized engine.
# Uses the Python on PATH (with numpy, lark, pytest, hypothesis, pybind11, cmeel-eigen,
# cmake, ninja); `make sanitize` provides them.
set -euo pipefail
cd "$(dirname "$0")/.."
build=build/asan
py=$(command -v python)
cmake -S . -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DSTLROB_SANITIZE=ON \
  -DPython_EXECUTABLE="$py" -Dpybind11_DIR="$("$py" -m pybind11 --cmakedir)" >/dev/null
cmake --build "$build" >/dev/null
# A package directory with the sanitized module, shadowing any installed stlrob.
pkg="$build/pkg/stlrob"
rm -rf "$build/pkg" && mkdir -p "$pkg"
cp python/stlrob/*.py python/stlrob/*.pyi python/stlrob/stl.lark "$pkg"/
cp "$build"/_core*.so "$pkg"/
asan="$(g++ -print-file-name=libasan.so) $(g++ -print-file-name=libstdc++.so)"
export ASAN_OPTIONS=detect_leaks=0:abort_on_error=1
export UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
export STLROB_SANITIZED=1
site=$("$py" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
# -S skips .pth files (an editable install's import hook); site-packages goes on the path.
tests=("$@")
[ ${#tests[@]} -gt 0 ] || tests=(tests/test_semantics.py tests/test_engine.py tests/test_nan.py tests/test_hostile.py tests/test_grad.py)
LD_PRELOAD="$asan" PYTHONPATH="$build/pkg:$site" "$py" -S -m pytest -p no:cacheprovider -q "${tests[@]}"
