"""Two or more stlrob builds side by side: ns/sample of suffix and prefix, interleaved rounds.

    python benchmarks/stl_compare.py DIR [DIR ...] [--sizes 1e3,1e4] [--formulas "F1;F2"] [--repeat 5]
    python benchmarks/stl_compare.py DIR DIR --check       # outputs byte for byte, no timing

Each DIR holds an ``stlrob`` package with its compiled ``_core`` (e.g. ``python`` of this
tree, or a copy of another revision's ``python/stlrob``).  The package is imported under
the name ``stlrob_<i>`` (its imports are relative), so all builds run in one process, one
call of each per round, with the streaming pass ``np.add(x, v, out=o)`` of the same
rounds as the reference.  Best of --repeat rounds; each round takes the best of a few
back-to-back calls.  Trace: x ~ N(0,1), v ~ N(1, 1.5^2), seed 0, one thread.

--check compares signal, suffix and prefix of the builds byte for byte instead (so
signed zeros count) on the formulas of CHECK, with each boundary and the strict until,
on traces of 1 to 70,000 samples, normal or with ties and signed zeros.
"""

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

PHI_RUN = "G(x<1 & (!(v<2) -> F[1,5] v<2))"
CHECK = [
    PHI_RUN, "G[0,10](x<1)", "F[0,10](x>0)", "F[0,100](x>0)", "F[0,1000](x>0)", "(x>0) U[0,20] (v>0)",
    "G(x > 0)", "F(x > 0)", "F[3,3](x>0)", "G[2,7](v>-x)", "F[1,2](x>0) & G[0,8](v<1)",
    "G[0,9](x>0) | F[5,600](v > 0)", "H[0,5](x>0)", "O[2,40](x > v)", "H(x>0)", "O(v>0)", "(x > 0) S (v > 0)",
    "G(F[0,3](x>0) -> H[1,4] v>0)", "F[0,2000](x>0)", "G[10,4100](x<v)", "x > 0 U v > 0", "G(x>0 U[0,8] v>0)",
    "F[0,5](G(x>0) | v < 0)", "G[0,511](x>0)", "F[0,513](v>0)", "G(F[0,3000] x>0)", "F[0,4097](x>0)",
]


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


def check(mods):
    rng = np.random.default_rng(0)
    cases = differ = 0
    for T in (1, 2, 7, 50, 300, 1000, 4097, 5000, 20000, 70000):
        for ties in (False, True):
            rows = rng.integers(-2, 3, (T, 2)).astype(float) if ties else rng.standard_normal((T, 2))
            if ties:
                rows[rng.random((T, 2)) < 0.2] = -0.0
            for f in CHECK:
                for kw in ({}, {"boundary": "pad"}, {"until": "strict"}):
                    mons = [m.compile(f, signals=("x", "v"), **kw) for m in mods]
                    for w in ("signal", "suffix", "prefix"):
                        outs = [getattr(mon, w)(rows).tobytes() for mon in mons]
                        cases += 1
                        if any(o != outs[0] for o in outs[1:]):
                            differ += 1
                            print(f"differs: T={T} ties={ties} {f} {kw} {w}", flush=True)
    print(f"byte comparison: {cases} cases, {differ} differ")
    return 1 if differ else 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", help="directories holding an stlrob package")
    ap.add_argument("--sizes", default="1e3,1e4,1e5,1e6")
    ap.add_argument("--formulas", default=f"{PHI_RUN};F[0,10](x>0);F[0,1000](x>0)", help="separated by ';'")
    ap.add_argument("--outputs", default="suffix,prefix")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--check", action="store_true", help="compare the outputs byte for byte instead of timing")
    args = ap.parse_args()
    mods = [load(i, d) for i, d in enumerate(args.dirs)]
    if args.check:
        return check(mods)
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
