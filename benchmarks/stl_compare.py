"""Two or more stlrob builds side by side: ns/sample of suffix and prefix, interleaved rounds.

    python benchmarks/stl_compare.py DIR [DIR ...] [--sizes 1e3,1e4] [--formulas "F1;F2"] [--repeat 5]

Each DIR holds an ``stlrob`` package with its compiled ``_core`` (e.g. ``python`` of this
tree, or a copy of another revision's ``python/stlrob``).  The package is imported under
the name ``stlrob_<i>`` (its imports are relative), so all builds run in one process, one
call of each per round, with the streaming pass ``np.add(x, v, out=o)`` of the same
rounds as the reference.  Best of --repeat rounds; each round takes the best of a few
back-to-back calls.  Trace: x ~ N(0,1), v ~ N(1, 1.5^2), seed 0, one thread.
"""

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

PHI_RUN = "G(x<1 & (!(v<2) -> F[1,5] v<2))"


def load(i, directory):
    init = Path(directory) / "stlrob" / "__init__.py"
    spec = importlib.util.spec_from_file_location(f"stlrob_{i}", init, submodule_search_locations=[str(init.parent)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def best(fn, inner):
    out = float("inf")
    for _ in range(inner):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", help="directories holding an stlrob package")
    ap.add_argument("--sizes", default="1e3,1e4,1e5,1e6")
    ap.add_argument("--formulas", default=f"{PHI_RUN};F[0,10](x>0);F[0,1000](x>0)", help="separated by ';'")
    ap.add_argument("--outputs", default="suffix,prefix")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    mods = [load(i, d) for i, d in enumerate(args.dirs)]
    formulas, outputs = args.formulas.split(";"), args.outputs.split(",")
    print("builds: " + ", ".join(f"[{i}] {d}" for i, d in enumerate(args.dirs)))
    for T in (int(float(s)) for s in args.sizes.split(",")):
        rng = np.random.default_rng(0)
        x, v = rng.standard_normal(T), 1.0 + 1.5 * rng.standard_normal(T)
        rows, o = np.ascontiguousarray(np.stack([x, v], 1)), np.empty(T)
        inner = max(3, min(50, 200000 // T))
        calls = {"stream": lambda x=x, v=v, o=o: np.add(x, v, out=o)}
        for i, m in enumerate(mods):
            for f in formulas:
                mon = m.compile(f, signals=("x", "v"))
                for w in outputs:
                    fn = getattr(mon, w)
                    calls[i, f, w] = lambda fn=fn, rows=rows: fn(rows)
        res = {}
        for _ in range(args.repeat):
            for k, fn in calls.items():
                res[k] = min(res.get(k, float("inf")), best(fn, inner))
        ns = {k: t / T * 1e9 for k, t in res.items()}
        print(f"T={T:.0e}: stream {ns['stream']:.2f} ns/sample; per build: ns/sample (/ stream)")
        for f in formulas:
            for w in outputs:
                cells = "  ".join(f"[{i}] {ns[i, f, w]:6.2f} ({ns[i, f, w] / ns['stream']:4.1f}x)"
                                  for i in range(len(mods)))
                print(f"  {f:34s} {w:7s} {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
