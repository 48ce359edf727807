"""Command line: `stlrob eval SPEC TRAJ` and `stlrob parse SPEC`.

User errors exit with status 2 and one line on stderr (a syntax error adds the caret
lines under it); `eval --check` exits 1 when the formula is violated.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from . import STLSyntaxError, compile, parse

MAX_SPEC_BYTES = 1_000_000
MAX_CSV_BYTES = 1 << 30  # a CSV trajectory is read into memory: bound it


class UserError(Exception):
    """A problem with the command's input; printed as one line, exit status 2."""


def _spec_text(spec: str) -> str:
    """SPEC is formula text, or @PATH to read it from a file."""
    if not spec.startswith("@"):
        return spec
    path = Path(spec[1:])
    try:
        if path.stat().st_size > MAX_SPEC_BYTES:
            raise UserError(f"{path}: spec file larger than {MAX_SPEC_BYTES} bytes")
        return path.read_text()
    except OSError as err:
        raise UserError(f"cannot read spec file {path}: {err.strerror}") from None


def _read_csv(text: str, name: str) -> Dict[str, np.ndarray]:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise UserError(f"{name}: no data (a CSV trajectory needs a header row and samples)")
    header = [h.strip() for h in lines[0].split(",")]
    if any(not h for h in header):
        raise UserError(f"{name}: empty column name in the header row {lines[0]!r}")
    if len(lines) == 1:
        raise UserError(f"{name}: empty trajectory (only a header row)")
    try:
        data = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as err:
        raise UserError(f"{name}: not a numeric CSV below the header: {err}") from None
    if data.shape[1] != len(header):
        raise UserError(f"{name}: {len(header)} columns in the header but {data.shape[1]} in the rows")
    return {h: data[:, i] for i, h in enumerate(header)}


def load_trajectory(path: str, signals: Optional[List[str]]):
    """Read TRAJ: .npy (2-D with --signals, or structured), .npz, .csv, or - (CSV on stdin)."""
    if path == "-":
        return _read_csv(sys.stdin.read(), "stdin")
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: no such file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".csv":
            if p.stat().st_size > MAX_CSV_BYTES:
                raise UserError(f"{path}: CSV larger than {MAX_CSV_BYTES} bytes; use .npy or .npz for large trajectories")
            return _read_csv(p.read_text(), path)
        if suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        if suffix == ".npy":
            a = np.load(p, allow_pickle=False)
            if a.dtype.names is not None:
                return a
            if signals is None:
                raise UserError(f"{path}: a plain .npy array needs --signals naming its columns, e.g. --signals x,v")
            if a.ndim == 1 and len(signals) == 1:
                a = a[:, None]
            if a.ndim != 2 or a.shape[1] != len(signals):
                raise UserError(f"{path}: array of shape {a.shape} does not have the {len(signals)} columns {signals}")
            return {name: a[:, i] for i, name in enumerate(signals)}
    except UserError:
        raise
    except (ValueError, OSError, EOFError) as err:
        raise UserError(f"{path}: cannot read: {err}") from None
    raise UserError(f"{path}: unknown format {suffix!r}; use .npy, .npz, .csv or - for CSV on stdin")


def _save_npy(path: str, array: np.ndarray) -> None:
    """Write atomically: a temporary file in the same folder, then rename."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent or ".", prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, array, allow_pickle=False)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _number(x: float):
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def cmd_eval(args) -> int:
    signals = [s.strip() for s in args.signals.split(",")] if args.signals else None
    monitor = compile(_spec_text(args.spec), boundary=args.boundary, until=args.until, rho_max=args.rho_max)
    traj = load_trajectory(args.traj, signals)
    if args.series == "prefix":
        series = monitor.prefix(traj)
    elif args.series == "suffix":
        series = monitor.suffix(traj)
    elif args.series == "signal":
        series = monitor.signal(traj)
    else:
        series = None
    rho = monitor.robustness(traj)
    satisfied = rho > 0
    if args.output:
        if series is None:
            raise UserError("--output needs one of --prefix, --suffix or --signal")
        _save_npy(args.output, series)
    if args.format == "json":
        out = {"formula": str(monitor.formula), "robustness": _number(rho), "satisfied": satisfied}
        if series is not None and not args.output:
            out[args.series] = [_number(float(v)) for v in series]
        print(json.dumps(out))
    else:
        print(f"robustness: {rho:.10g}")
        print(f"satisfied: {'yes' if satisfied else 'no'}")
        if series is not None and not args.output:
            print(f"{args.series}:")
            for v in series:
                print(f"{v:.10g}")
    return 1 if args.check and not satisfied else 0


def cmd_parse(args) -> int:
    formula = parse(_spec_text(args.spec))
    print(formula)
    print("signals: " + ", ".join(formula.signals()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stlrob", description="Signal Temporal Logic robustness.")
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("eval", help="robustness of a formula on a trajectory",
                        description="Print the robustness at t=0 and whether the formula is satisfied.")
    ev.add_argument("spec", help='formula text, e.g. "G(x < 1)", or @FILE to read it from a file')
    ev.add_argument("traj", help="trajectory: .npy (2-D with --signals, or structured), .npz, .csv, or - for CSV on stdin")
    ev.add_argument("--signals", help="column names of a plain 2-D .npy array, e.g. x,v")
    group = ev.add_mutually_exclusive_group()
    for name in ("prefix", "suffix", "signal"):
        group.add_argument(f"--{name}", dest="series", action="store_const", const=name,
                           help=f"also output the {name} robustness at every step")
    ev.add_argument("--format", choices=("text", "json"), default="text")
    ev.add_argument("--output", metavar="FILE.npy", help="write the --prefix/--suffix/--signal series to an .npy file")
    ev.add_argument("--boundary", choices=("clip", "pad"), default="clip", help="end of trace handling (default clip)")
    ev.add_argument("--until", choices=("nonstrict", "strict"), default="nonstrict")
    ev.add_argument("--rho-max", type=float, default=math.inf, help="robustness of true and empty windows (default inf)")
    ev.add_argument("--check", action="store_true", help="exit with status 1 when the formula is violated")
    ev.set_defaults(run=cmd_eval)
    pa = sub.add_parser("parse", help="print the canonical form and the signals of a formula")
    pa.add_argument("spec", help="formula text or @FILE")
    pa.set_defaults(run=cmd_parse)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except STLSyntaxError as err:
        print(f"stlrob: error: {err}", file=sys.stderr)
    except (UserError, ValueError, KeyError, TypeError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"stlrob: error: {msg}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
