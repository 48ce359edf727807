"""STL robustness speed: stlrob against a vectorized NumPy/SciPy baseline and the peers.

Prints ns/sample (best of --repeat, one thread) for T in --sizes and six formulas:
(a "stream" column first: np.add(x, v, out=o), a pass that reads x and v and writes one
output, the memory-bandwidth floor the targets compare phi_run's suffix and prefix to)
G[0,10](x<1), F[0,w](x>0) for w in 10/100/1000, the paper's phi_run and
(x>0) U[0,20] (v>0).  Columns: stlrob suffix, prefix, online push (from Python, one
float64 NumPy row per call, on min(T, 20000) samples), the NumPy/SciPy robustness
signal written below (scipy.ndimage sliding min/max when scipy imports, else a pure
NumPy van Herk/Gil-Werman window), and argus, RTAMT (discrete-time offline) and mtl
when importable.  Ratios in brackets are relative to stlrob suffix (all these compute
the whole robustness signal; for future-only formulas suffix == signal).  Peer times
cover the evaluation call only, not building their input objects.  Trace: x ~ N(0,1),
v ~ N(1, 1.5^2), i.i.d., seed 0.

Before timing, a T=200 trace checks that stlrob's signal equals the NumPy baseline
exactly (assert) and reports each peer's difference to stlrob (RTAMT's until is the
strict [t,t') one: compared to until="strict").  A "targets" section ends the output:
at every T, phi_run's suffix and prefix against the stream of the same rounds (issue
12: <= 3x, <= 5x) and the suffix of F[0,1000] against F[0,10] (<= 1.5x).

    python benchmarks/stl_speed.py --peers-python /work/venv-peers/bin/python
    python benchmarks/stl_speed.py --quick                 # T up to 1e5
    python benchmarks/stl_speed.py --sizes 1000,1000000 --repeat 3 --json out.json

--peers-python re-runs the NumPy/SciPy and peer measurements in that interpreter (this
script with --worker, exchanging JSON lines over a pipe), interleaved one call at a
time with the stlrob runs, so every number comes from one run of this script.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

try:
    from scipy.ndimage import maximum_filter1d, minimum_filter1d
except ImportError:
    minimum_filter1d = maximum_filter1d = None

INF = math.inf
PUSH_MAX = 20000                 # online push is timed on min(T, PUSH_MAX) samples
MAX_T = {"mtl": 10**4}           # mtl is quadratic-ish: never beyond this
PEERS = ("argus", "rtamt", "mtl")
REPEAT_BUDGET = 5.0              # seconds: no further repeats of an implementation past this


# ---------------------------------------------------------------- NumPy/SciPy baseline
def window(r, lo, hi, op, use_scipy=True):
    """out[t] = op(r[t+lo .. min(t+hi, T-1)]), op's identity where that is empty (clip)."""
    T, n = len(r), hi - lo + 1
    ident = INF if op is np.minimum else -INF
    if use_scipy and minimum_filter1d is not None:
        filt = minimum_filter1d if op is np.minimum else maximum_filter1d
        g = filt(r, n, mode="constant", cval=ident, origin=-(n // 2))  # op(r[i .. i+n-1])
    else:  # van Herk/Gil-Werman: blocks of n, in-block prefix and suffix scans
        nb = -(-(T + n - 1) // n)
        a = np.full(nb * n, ident)
        a[:T] = r
        a = a.reshape(nb, n)
        pre = op.accumulate(a, axis=1).ravel()
        suf = op.accumulate(a[:, ::-1], axis=1)[:, ::-1].ravel()
        g = op(suf[:T], pre[n - 1:n - 1 + T])
    out = np.full(T, ident)
    if lo < T:
        out[:T - lo] = g[lo:]
    return out


def np_G(b):
    return lambda x, v, s: window(1.0 - x, 0, b, np.minimum, s)


def np_F(w):
    return lambda x, v, s: window(x - 0.0, 0, w, np.maximum, s)


def np_run(x, v, s):
    b = 2.0 - v                                                  # rho(v < 2)
    body = np.minimum(1.0 - x, np.maximum(b, window(b, 1, 5, np.maximum, s)))
    return np.minimum.accumulate(body[::-1])[::-1]               # unbounded G


def np_until(x, v, s, K=20):
    T = len(x)
    p = np.concatenate([x - 0.0, np.full(K, INF)])
    q = np.concatenate([v - 0.0, np.full(K, -INF)])              # t' past the end: empty
    m, out = np.full(T, INF), np.full(T, -INF)
    for k in range(K + 1):                                       # t' = t + k
        np.minimum(m, p[k:k + T], out=m)                         # min p over [t, t']
        np.maximum(out, np.minimum(q[k:k + T], m), out=out)
    return out


def _spec(stl, argus, rtamt, mtl, aps, numpy):
    return {"stlrob": stl, "argus": argus, "rtamt": rtamt, "mtl": mtl, "aps": aps, "numpy": numpy}


FORMULAS = {
    "G[0,10](x<1)": _spec("G[0,10](x<1)", "G[0,10](x<1.0)", "always[0:10](x<1)", "G[0,10](a)",
                          lambda x, v: {"a": 1.0 - x}, np_G(10)),
    **{f"F[0,{w}](x>0)": _spec(f"F[0,{w}](x>0)", f"F[0,{w}](x>0.0)", f"eventually[0:{w}](x>0)",
                               f"F[0,{w}](a)", lambda x, v: {"a": x}, np_F(w)) for w in (2, 10, 100, 1000)},
    "phi_run": _spec("G(x<1 & (!(v<2) -> F[1,5] v<2))", "G(x<1.0 && (!(v<2.0) -> F[1,5] v<2.0))",
                     "always((x<1) and ((not(v<2)) implies (eventually[1:5](v<2))))",
                     "G((a & (~b -> F[1,5](b))))", lambda x, v: {"a": 1.0 - x, "b": 2.0 - v}, np_run),
    "(x>0) U[0,20] (v>0)": _spec("(x>0) U[0,20] (v>0)", "(x>0.0) U[0,20] (v>0.0)",
                                 "(x>0) until[0:20] (v>0)", "(a U[0,20] b)",
                                 lambda x, v: {"a": x, "b": v}, np_until),
}
BENCH = [k for k in FORMULAS if k != "F[0,2](x>0)"]   # F[0,2] only for the argus bug case
ARGUS_BUG = [0, 0, 0, 0, 5, 0, 0, 0, 0, 0]


def best_call(fn, inner, cap=0.2):
    """Best of `inner` back-to-back calls (fewer once `cap` seconds are spent): warm caches."""
    best, stop = INF, time.perf_counter() + cap
    for _ in range(inner):
        t0 = time.perf_counter()
        fn()
        t1 = time.perf_counter()
        best = min(best, t1 - t0)
        if t1 > stop:
            break
    return best


def trace(T, seed):
    rng = np.random.default_rng(seed)
    return rng.standard_normal(T), 1.0 + 1.5 * rng.standard_normal(T)


def digest(x, v):
    return hashlib.sha1(x.tobytes() + v.tobytes()).hexdigest()[:16]


# ---------------------------------------------------------------- peers: (run, to_signal)
def make_argus(f, x, v):
    import argus
    ts = np.arange(len(x), dtype=float).tolist()
    sig = lambda a: argus.FloatSignal.from_samples(list(zip(ts, a.tolist())), interpolation_method="constant")  # noqa: E731
    trace_, expr = argus.Trace({"x": sig(x), "v": sig(v)}), argus.parse_expr(f["argus"])
    run = lambda: argus.eval_robust_semantics(expr, trace_, interpolation_method="constant")  # noqa: E731
    return run, lambda r: np.array([np.nan if (a := r.at(t)) is None else a for t in ts])


def make_rtamt(f, x, v):
    import rtamt
    cls = getattr(rtamt, "StlDiscreteTimeOfflineSpecification", None) or next(
        getattr(rtamt, n) for n in dir(rtamt) if "DiscreteTimeOffline" in n)
    spec = cls()
    spec.declare_var("x", "float")
    spec.declare_var("v", "float")
    spec.spec = f["rtamt"]
    spec.parse()
    data = {"time": list(range(len(x))), "x": x.tolist(), "v": v.tolist()}
    return (lambda: spec.evaluate(data)), (lambda r: np.array([p[1] for p in r], dtype=float))


def make_mtl(f, x, v):
    import mtl
    phi, T = mtl.parse(f["mtl"]), len(x)
    data = {k: list(zip(range(T), a.tolist())) for k, a in f["aps"](x, v).items()}

    def to_signal(r):  # mtl lists the points where the (step) signal changes
        t, val = np.array([p[0] for p in r], float), np.array([p[1] for p in r], float)
        return val[np.maximum(np.searchsorted(t, np.arange(T), side="right") - 1, 0)]
    return (lambda: phi(data, time=None, quantitative=True, dt=1)), to_signal


class Worker:
    """NumPy baseline and peers; runs in this process or behind --worker."""

    def __init__(self):
        self.numpy = "scipy" if minimum_filter1d is not None else "numpy (van Herk)"
        self.peers = {}
        for name, make in (("argus", make_argus), ("rtamt", make_rtamt), ("mtl", make_mtl)):
            try:
                __import__(name)
                self.peers[name] = make
            except ImportError:
                pass
        self.runs = {}

    def hello(self):
        from importlib.metadata import version
        dists = {"numpy": "numpy", "scipy": "scipy", "argus": "argus-temporal-logic", "rtamt": "rtamt",
                 "mtl": "metric-temporal-logic"}
        vers = {}
        for k, d in dists.items():
            try:
                vers[k] = version(d)
            except Exception:  # noqa: BLE001 - not installed
                pass
        return {"numpy_impl": self.numpy, "peers": list(self.peers), "versions": vers,
                "python": sys.version.split()[0]}

    def signals(self, keys, x, v):
        x, v = np.asarray(x, float), np.asarray(v, float)
        out = {}
        for k in keys:
            f, res = FORMULAS[k], {}
            res["numpy (van Herk)"] = f["numpy"](x, v, False).tolist()
            if minimum_filter1d is not None:
                res["scipy"] = f["numpy"](x, v, True).tolist()
            for name, make in self.peers.items():
                try:
                    run, to_signal = make(f, x, v)
                    res[name] = to_signal(run()).tolist()
                except BaseException as err:  # noqa: BLE001 - argus panics are BaseException
                    res[name] = f"error: {type(err).__name__}: {err}"
            out[k] = res
        return out

    def setup(self, key, T, seed, impls):
        x, v = trace(T, seed)
        f = FORMULAS[key]
        self.runs = {"numpy": lambda: f["numpy"](x, v, True)}
        for name in impls:
            if name in self.peers:
                self.runs[name] = self.peers[name](f, x, v)[0]
        return {"digest": digest(x, v), "ready": list(self.runs)}

    def time(self, impl, inner=1):
        return best_call(self.runs[impl], inner)


def worker_main():
    out, sys.stdout = sys.stdout, sys.stderr      # peers' prints must not reach the pipe
    w = Worker()
    for line in sys.stdin:
        req = json.loads(line)
        try:
            reply = {"ok": getattr(w, req.pop("op"))(**req)}
        except BaseException as err:  # noqa: BLE001
            reply = {"error": f"{type(err).__name__}: {err}"}
        out.write(json.dumps(reply) + "\n")
        out.flush()


class Remote:
    def __init__(self, python):
        self.p = subprocess.Popen([python, os.path.abspath(__file__), "--worker"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, bufsize=1)

    def __getattr__(self, op):
        def call(**kw):
            self.p.stdin.write(json.dumps({"op": op, **kw}) + "\n")
            reply = json.loads(self.p.stdout.readline() or '{"error": "worker died"}')
            if "error" in reply:
                msg = f"worker {op}: {reply['error']}"
                raise RuntimeError(msg)
            return reply["ok"]
        return call


# ---------------------------------------------------------------- main process
def maxdiff(a, ref):
    """(max |a - ref|, number of positions that differ, first one); equal infs match."""
    a = np.asarray(a, float)
    with np.errstate(invalid="ignore"):
        same = (a == ref) | (np.isnan(a) & np.isnan(ref))
        d = np.where(same, 0.0, np.abs(a - ref))
    d[np.isnan(d)] = INF
    bad = np.flatnonzero(~same)
    return float(d.max()), len(bad), (int(bad[0]) if len(bad) else None)


def correctness(stlrob, backend):
    x, v = trace(200, 1)
    rows = np.stack([x, v], 1)
    got = backend.signals(keys=BENCH, x=x.tolist(), v=v.tolist())
    report, peers = {}, [p for p in PEERS if p in got[BENCH[0]]]
    print("correctness, T=200, seed 1: max |peer - stlrob| (positions differing of 200, first t)")
    print("| formula | " + " | ".join(peers) + " |")
    print("|---|" + "---|" * len(peers))
    for k in BENCH:
        text = FORMULAS[k]["stlrob"]
        ref = {u: stlrob.compile(text, signals=("x", "v"), until=u).signal(rows) for u in ("nonstrict", "strict")}
        for impl in ("scipy", "numpy (van Herk)"):
            if impl in got[k]:
                assert np.array_equal(np.array(got[k][impl]), ref["nonstrict"]), f"{impl} != stlrob: {k}"
        cells, report[k] = [], {}
        for p in peers:
            res = got[k][p]
            u = "strict" if p == "rtamt" else "nonstrict"
            if isinstance(res, str):
                cells.append(res[:60])
                continue
            m, n, first = report[k][p] = maxdiff(res, ref[u])
            cells.append("0" if n == 0 else f"{m:.3g} ({n}, t={first})")
        if peers:
            print(f"| {k} | " + " | ".join(cells) + " |")
    ours = ", ".join(i for i in got[BENCH[0]] if i not in PEERS)
    print(f"stlrob signal == NumPy baseline exactly on all formulas ({ours})")
    bx = np.array(ARGUS_BUG, float)
    bug = backend.signals(keys=["F[0,2](x>0)"], x=bx.tolist(), v=np.zeros(len(bx)).tolist())["F[0,2](x>0)"]
    ref = stlrob.compile("F[0,2](x>0)", signals=("x", "v")).signal(np.stack([bx, 0 * bx], 1))
    print(f"\nargus bug case: x={ARGUS_BUG}, F[0,2](x>0); right answer (stlrob): {ref.tolist()}")
    for p in PEERS:
        if p in bug:
            print(f"  {p:6s}: {bug[p] if isinstance(bug[p], str) else [float(a) for a in bug[p]]}")
    report["argus_bug_case"] = {"x": ARGUS_BUG, "stlrob": ref.tolist(), **{p: bug[p] for p in PEERS if p in bug}}
    return report


def fmt(ns, base=None):
    if ns is None:
        return "-"
    s = f"{ns:.1f}" if ns < 100 else f"{ns:,.0f}"
    if base:
        r = ns / base
        s += f" ({r:.1f}x)" if r < 10 else f" ({r:,.0f}x)"
    return s


def bench(stlrob, backend, peers, sizes, repeat, budget, seed=0):
    results = {}
    for key in BENCH:
        mon = stlrob.compile(FORMULAS[key]["stlrob"], signals=("x", "v"))
        results[key], last = {}, {}
        for T in sizes:
            x, v = trace(T, seed)
            rows = np.ascontiguousarray(np.stack([x, v], 1))
            want = [p for p in peers if T <= MAX_T.get(p, T) and last.get(p, 0) * T * 1e-9 <= budget]
            ready = backend.setup(key=key, T=T, seed=seed, impls=want)
            assert ready["digest"] == digest(x, v), "the worker built a different trace"
            n, push_rows = min(T, PUSH_MAX), list(rows[:min(T, PUSH_MAX)])

            inner = max(3, min(50, 200000 // T))   # back-to-back calls per round (cap: 0.2 s)

            def push_all(mon=mon, push_rows=push_rows):
                push = mon.online().push
                t0 = time.perf_counter()
                for r in push_rows:
                    push(r)
                return time.perf_counter() - t0
            # (Loop values bound as defaults: each lambda runs in this iteration only.)
            rounds = max(1, inner * T // n)
            out_ = np.empty(T)
            impls = {"stream": lambda x=x, v=v, o=out_, inner=inner: best_call(lambda: np.add(x, v, out=o), inner),
                     "suffix": lambda mon=mon, rows=rows, inner=inner: best_call(lambda: mon.suffix(rows), inner),
                     "prefix": lambda mon=mon, rows=rows, inner=inner: best_call(lambda: mon.prefix(rows), inner),
                     "push": lambda rounds=rounds, f=push_all: min(f() for _ in range(rounds)),
                     **{r: (lambda r=r, inner=inner: backend.time(impl=r, inner=inner)) for r in ready["ready"]}}
            best, spent = {}, {}
            for _rep in range(repeat):            # interleaved: one run of each per round
                for name, fn in impls.items():
                    if spent.get(name, 0) > REPEAT_BUDGET:
                        continue                 # slow peers: fewer repeats
                    dt = fn()
                    best[name], spent[name] = min(best.get(name, INF), dt), spent.get(name, 0) + dt
            ns = {k: best[k] / (n if k == "push" else T) * 1e9 for k in best}
            last.update({p: ns[p] for p in peers if p in ns})
            results[key][T] = ns
            print(f"  {key:22s} T={T:>8,d}  " + "  ".join(f"{k} {fmt(v)}" for k, v in ns.items()), flush=True)
    return results


def tlabel(T):
    e = round(math.log10(T))
    return f"1e{e}" if 10**e == T else str(T)


OWN = ("stream", "suffix", "prefix", "push")   # columns printed without a ratio


def table(results, sizes, cols):
    lines = ["| formula | T | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for key in BENCH:
        for T in sizes:
            r = results[key][T]
            lines.append(f"| {key} | {tlabel(T)} | " + " | ".join(
                fmt(r.get(c), None if c in OWN else r["suffix"]) for c in cols) + " |")
    return "\n".join(lines)


def targets(results, sizes):
    Tm = max(sizes)
    at = "" if Tm == 10**6 else f" [measured at T={tlabel(Tm)}; the target is stated at T=1e6]"
    run = results["phi_run"][Tm]
    worst = max(BENCH, key=lambda k: results[k][Tm]["push"])
    rows = []
    for T in sizes:  # against the streaming pass np.add(x, v, out=o) of the same round
        r = results["phi_run"][T]
        rows.append((f"T={tlabel(T)}: suffix of phi_run / stream <= 3", r["suffix"] / r["stream"], 3,
                     f"{r['suffix']:.2f} / {r['stream']:.2f} ns/sample = {r['suffix'] / r['stream']:.1f}x"))
        rows.append((f"T={tlabel(T)}: prefix of phi_run / stream <= 5", r["prefix"] / r["stream"], 5,
                     f"{r['prefix']:.2f} / {r['stream']:.2f} ns/sample = {r['prefix'] / r['stream']:.1f}x"))
        wide, narrow = results["F[0,1000](x>0)"][T]["suffix"], results["F[0,10](x>0)"][T]["suffix"]
        rows.append((f"T={tlabel(T)}: suffix of F[0,1000] / F[0,10] <= 1.5", wide / narrow, 1.5,
                     f"{wide:.2f} / {narrow:.2f} ns/sample = {wide / narrow:.2f}x"))
    rows += [("suffix of phi_run < 5 ns/sample", run["suffix"], 5, f"{run['suffix']:.2f} ns/sample"),
            ("prefix of phi_run < 10 ns/sample", run["prefix"], 10, f"{run['prefix']:.2f} ns/sample"),
            ("online push (phi_run) < 1 us", run["push"], 1000, f"{run['push']:.0f} ns/push")]
    out = {}
    print("\ntargets" + at)
    for name, val, lim, shown in rows:
        ok = val <= lim if "<=" in name else val < lim
        out[name] = {"value": val, "pass": bool(ok)}
        print(f"  {'PASS' if ok else 'FAIL'}  {name}: {shown}")
    print(f"  (info) slowest push: {worst}, {results[worst][Tm]['push']:.0f} ns/push")
    return out


def machine():
    model = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    return {"cpu": model, "nproc": os.cpu_count(), "loadavg": os.getloadavg(), "python": sys.version.split()[0],
            "numpy": np.__version__}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,100000,1000000", help="comma-separated T values")
    ap.add_argument("--quick", action="store_true", help="T up to 1e5")
    ap.add_argument("--repeat", type=int, default=5, help="best of this many runs (slow peers: fewer)")
    ap.add_argument("--peers-python", help="interpreter with scipy/argus/rtamt/mtl (runs this script with --worker)")
    ap.add_argument("--peer-budget", type=float, default=30.0,
                    help="skip a peer at T when its previous ns/sample predicts a run over this many seconds")
    ap.add_argument("--json", help="write all numbers to this file")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker_main()
    import stlrob
    sizes = sorted(int(float(s)) for s in args.sizes.split(","))
    if args.quick:
        sizes = [s for s in sizes if s <= 10**5]
    backend = Remote(args.peers_python) if args.peers_python else Worker()
    info = {"machine": machine(), "stlrob": stlrob.__version__, "worker": backend.hello(), "sizes": sizes,
            "repeat": args.repeat, "argv": sys.argv[1:]}
    mach, wk = info["machine"], info["worker"]
    print(f"machine: {mach['cpu']}, {mach['nproc']} cpus, load {mach['loadavg'][0]:.2f}; python {mach['python']}, "
          f"numpy {mach['numpy']}, one thread")
    print(f"baseline/peers in python {wk['python']}: {wk['numpy_impl']}; " +
          ", ".join(f"{k} {v}" for k, v in wk["versions"].items()) + "\n")
    info["correctness"] = correctness(stlrob, backend)
    peers = [p for p in PEERS if p in wk["peers"]]
    print(f"\ntiming (ns/sample; push: ns/push on min(T, {PUSH_MAX}) samples), best of {args.repeat}:")
    results = bench(stlrob, backend, peers, sizes, args.repeat, args.peer_budget)
    cols = ["stream", "suffix", "prefix", "push", wk["numpy_impl"].split()[0]] + peers
    for r in results.values():                   # the worker's baseline is timed under "numpy"
        for d in r.values():
            d[cols[4]] = d.pop("numpy")
    print(f"\nns/sample (best of {args.repeat}; in brackets: / stlrob suffix; '-': skipped, too slow)")
    print(table(results, sizes, cols))
    info["results"] = results
    info["targets"] = targets(results, sizes)
    info["machine"]["loadavg_end"] = os.getloadavg()
    print(f"load average at the end: {info['machine']['loadavg_end'][0]:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(info, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
