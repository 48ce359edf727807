"""Value + gradient of robustness for a batch of traces: stlrob (classical and smooth)
beside STLCG++ (`pip install stlcgpp`) when it is installed.

    python benchmarks/grad_speed.py [--batch 64] [--lengths 1000 10000] [--beta 10]
                                    [--stlcg-traces 4] [--threads 1]
                                    [--until-widths 10 1000] [--until-length 100000] [--skip-table]

For each formula and length T: the robustness of `--batch` traces and its gradient
with respect to every sample.  stlrob: `robustness_batch` + `vjp_batch(..., "robustness")`
(smooth: semantics="smooth", temperature=beta); STLCG++: `robustness` (time at index 0)
with approx_method="logsumexp" (and "true", its max/min), then `backward()`.  STLCG++
builds T x T masks per trace, so it runs trace by trace on `--stlcg-traces` traces
and its time is scaled to the batch (printed as such); shapes whose masks would need
more than `--stlcg-max-gb` are skipped.  Values are compared where the two semantics
coincide (docs/semantics.md#smooth-semantics).  Best of `--repeat` rounds, wall time.

Then the bounded until's cost against its width: value + gradient of
`(x > 0) U[0,w] (v > 0)` on one trace of `--until-length` samples for each width in
`--until-widths`, in ns per sample, both semantics (O(1) per sample whatever w).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import stlrob

FORMULAS = {  # name: (stlrob text, window width for the STLCG++ memory estimate)
    "G[0,100](x<1)": ("G[0,100](x < 1)", 100),
    "F[0,100](x>0)": ("F[0,100](x > 0)", 100),
    "(x>0) U[0,20] (v>0)": ("(x > 0) U[0,20] (v > 0)", 20),
    "phi_run": ("G(x < 1 & (!(v < 2) -> F[1,5] v < 2))", 5),
}


def stlcg_formula(name):
    from stlcgpp import formula as sf

    x = sf.Predicate("x", lambda s: s[..., 0])
    v = sf.Predicate("v", lambda s: s[..., 1])
    if name.startswith("G[0,100]"):
        return sf.Always(sf.LessThan(x, 1.0), interval=[0, 100])
    if name.startswith("F[0,100]"):
        return sf.Eventually(sf.GreaterThan(x, 0.0), interval=[0, 100])
    if name.startswith("(x>0) U"):
        return sf.Until(sf.GreaterThan(x, 0.0), sf.GreaterThan(v, 0.0), interval=[0, 20])
    body = sf.And(sf.LessThan(x, 1.0), sf.Implies(sf.Negation(sf.LessThan(v, 2.0)),
                                                  sf.Eventually(sf.LessThan(v, 2.0), interval=[1, 5])))
    return sf.Always(body)


def stlcg_gigabytes(name, T, width):
    """Rough size of STLCG++'s largest masked tensors (float32 + bool) for one trace."""
    per = (T + width + 1) * T * 5 / 2**30
    return per * (width + 1 if "U[" in name else 3)


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lengths", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--beta", type=float, default=10.0, help="inverse temperature of the smooth semantics")
    ap.add_argument("--stlcg-traces", type=int, default=4, help="traces STLCG++ runs (time scaled to --batch)")
    ap.add_argument("--stlcg-max-gb", type=float, default=6.0)
    ap.add_argument("--threads", type=int, default=1, help="stlrob worker threads (torch: torch.set_num_threads)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--until-widths", type=int, nargs="*", default=[10, 1000], help="w of (x > 0) U[0,w] (v > 0)")
    ap.add_argument("--until-length", type=int, default=100_000, help="T of the until-width rows")
    ap.add_argument("--skip-table", action="store_true", help="only the until-width rows")
    args = ap.parse_args(argv)
    if not args.skip_table:
        table(args)
    if args.until_widths:
        until_widths(args)


def value_and_gradient(m, rows, lengths, threads):
    """A call that computes the robustness of each trace of `rows` and its gradient."""
    ones = np.ones(len(lengths))

    def run():
        rob = m.robustness_batch(rows, lengths=lengths, threads=threads)
        grad = m.vjp_batch(rows, ones, "robustness", lengths=lengths, threads=threads)
        return rob, grad

    return run


def traces(rng, n):
    return np.column_stack([rng.standard_normal(n), 1 + 1.5 * rng.standard_normal(n)])


def until_widths(args):
    T = args.until_length
    rows = traces(np.random.default_rng(0), T)
    print(f"\n(x > 0) U[0,w] (v > 0), one trace of T = {T}, beta {args.beta}: value + gradient, ns per sample")
    print(f"{'w':>8} {'classical':>10} {'smooth':>10}")
    for w in args.until_widths:
        times = []
        for kw in ({}, {"semantics": "smooth", "temperature": args.beta}):
            m = stlrob.compile(f"(x > 0) U[0,{w}] (v > 0)", signals=("x", "v"), **kw)
            run = value_and_gradient(m, rows, [T], args.threads)
            run()  # warms the buffers up
            times.append(best(run, args.repeat) / T * 1e9)
        print(f"{w:>8} {times[0]:>10.0f} {times[1]:>10.0f}", flush=True)


def table(args):
    try:
        import torch
        from stlcgpp import formula as _  # noqa: F401

        torch.set_num_threads(args.threads)
        have_stlcg = True
    except ImportError as err:
        print(f"STLCG++ not available ({err}): stlrob only")
        have_stlcg = False
    print(f"batch {args.batch}, beta {args.beta}, threads {args.threads}, {os.cpu_count()} cores; times in ms "
          "(value + gradient of the batch)")
    header = f"{'formula':22} {'T':>6} {'classical':>10} {'smooth':>10} {'sm/cl':>6}"
    if have_stlcg:
        header += f" {'stlcg++ lse':>12} {'ratio':>8} {'stlcg++ max':>12} {'ratio':>8}  value diff (lse, max)"
    print(header)
    rng = np.random.default_rng(0)
    for name, (text, width) in FORMULAS.items():
        for T in args.lengths:
            rows = traces(rng, args.batch * T)
            out = {}
            for sem, kw in (("classical", {}), ("smooth", {"semantics": "smooth", "temperature": args.beta})):
                m = stlrob.compile(text, signals=("x", "v"), **kw)
                run = value_and_gradient(m, rows, [T] * args.batch, args.threads)
                value = run()[0]  # also warms the buffers up
                out[sem] = (best(run, args.repeat), value)
            line = f"{name:22} {T:>6} {out['classical'][0] * 1e3:>10.1f} {out['smooth'][0] * 1e3:>10.1f} " \
                   f"{out['smooth'][0] / out['classical'][0]:>6.1f}"
            if have_stlcg:
                line += stlcg_columns(name, T, width, rows, out, args)
            print(line, flush=True)


def stlcg_columns(name, T, width, rows, out, args):
    import torch

    if stlcg_gigabytes(name, T, width) > args.stlcg_max_gb:
        return f" {'(skipped: ~' + format(stlcg_gigabytes(name, T, width), '.0f') + ' GB of masks per trace)':>42}"
    phi = stlcg_formula(name)
    k = min(args.stlcg_traces, args.batch)
    traces = [torch.tensor(rows[e * T:(e + 1) * T], dtype=torch.float32) for e in range(k)]
    cols = []
    diffs = []
    for method, ours in (("logsumexp", out["smooth"]), ("true", out["classical"])):
        values = []

        def run(method=method, values=values):
            values.clear()
            for tr in traces:
                x = tr.clone().requires_grad_(True)
                rob = phi.robustness(x, approx_method=method, temperature=args.beta)
                rob.backward()
                values.append(float(rob.detach()))

        run()  # warm-up
        seconds = best(run, max(1, args.repeat - 1)) * args.batch / k
        cols.append(f" {seconds * 1e3:>12.1f} {seconds / ours[0]:>7.0f}x")
        diffs.append(np.max(np.abs(np.array(values) - ours[1][:k])))
    return "".join(cols) + f"  {diffs[0]:.2g}, {diffs[1]:.2g}"


if __name__ == "__main__":
    main()
