"""Command line: `stlrob eval SPEC TRAJ` and `stlrob parse SPEC`.

User errors exit with status 2 and one line on stderr (a syntax error adds the caret
lines under it); `eval --check` exits 1 when the formula is violated.
"""

from __future__ import annotations

import argparse
import io
import itertools
import json
import math
import os
import stat
import sys
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, TextIO

import numpy as np

from . import STLSyntaxError, compile, parse

MAX_SPEC_BYTES = 1_000_000
# A CSV trajectory is parsed as a stream into one float64 array: at most 4 bytes of text
# per value ("0,0\n"), so the array takes at most 4x this.  Use .npy for more.
MAX_CSV_BYTES = 1 << 28


class UserError(Exception):
    """A problem with the command's input; printed as one line, exit status 2."""


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _input_file(path: Path, what: str, streams_ok: bool = False) -> os.stat_result:
    """stat() a file the user names, with one-line errors; FIFOs and devices only when
    the reader streams."""
    try:
        st = path.stat()
    except FileNotFoundError:
        msg = f"{path}: no such file"
        raise UserError(msg) from None
    except OSError as err:
        msg = f"{path}: cannot read {what}: {err.strerror}"
        raise UserError(msg) from None
    if stat.S_ISREG(st.st_mode) or (streams_ok and (stat.S_ISFIFO(st.st_mode) or stat.S_ISCHR(st.st_mode))):
        return st
    msg = f"{path}: is {_kind(st.st_mode)}, not a {what}"
    raise UserError(msg)


def _spec_text(spec: str) -> str:
    """SPEC is formula text, or @PATH to read it from a file."""
    if not spec.startswith("@"):
        return spec
    path = Path(spec[1:])
    try:
        _input_file(path, "spec file", streams_ok=True)
        with open(path, encoding="utf-8") as f:
            text = f.read(MAX_SPEC_BYTES + 1)
    except UserError as err:
        msg = f"cannot read spec file: {err}"
        raise UserError(msg) from None
    except OSError as err:
        msg = f"cannot read spec file {path}: {err.strerror}"
        raise UserError(msg) from None
    except UnicodeDecodeError as err:
        msg = f"spec file {path} is not UTF-8 text (byte {err.start})"
        raise UserError(msg) from None
    if len(text) > MAX_SPEC_BYTES:
        msg = f"{path}: spec file larger than {MAX_SPEC_BYTES} bytes"
        raise UserError(msg)
    return text


def _csv_lines(stream: TextIO, name: str) -> Iterator[str]:
    """The stream's lines that are not blank or comments, at most MAX_CSV_BYTES in all."""
    left = MAX_CSV_BYTES
    while True:
        line = stream.readline(left + 1)  # a bounded read, even for one endless line
        if not line:
            return
        left -= len(line)
        if left < 0:
            msg = f"{name}: CSV larger than {MAX_CSV_BYTES} bytes; use .npy or .npz for large trajectories"
            raise UserError(msg)
        text = line.strip()
        if text and not text.startswith("#"):
            yield line


def _read_csv(stream: TextIO, name: str) -> Dict[str, np.ndarray]:
    """A header row of names, then rows of numbers; parsed as a stream (numpy's C
    reader, in chunks), so memory is the array itself."""
    lines = _csv_lines(stream, name)
    header_line = next(lines, None)
    if header_line is None:
        msg = f"{name}: no data (a CSV trajectory needs a header row and samples)"
        raise UserError(msg)
    header = [h.strip() for h in header_line.split(",")]
    if any(not h for h in header):
        msg = f"{name}: empty column name in the header row {header_line.strip()!r}"
        raise UserError(msg)
    _check_unique(header, f"{name}: the header row")
    first = next(lines, None)
    if first is None:
        msg = f"{name}: empty trajectory (only a header row)"
        raise UserError(msg)
    try:
        data = np.loadtxt(itertools.chain([first], lines), delimiter=",", comments="#", ndmin=2, dtype=np.float64)
    except ValueError as err:
        msg = f"{name}: not a numeric CSV below the header: {err}"
        raise UserError(msg) from None
    if data.shape[1] != len(header):
        msg = f"{name}: {len(header)} columns in the header but {data.shape[1]} in the rows"
        raise UserError(msg)
    return {h: data[:, i] for i, h in enumerate(header)}


def _check_unique(names: List[str], where: str) -> None:
    seen = set()
    for n in names:
        if n in seen:
            msg = f"{where} names {n!r} twice"
            raise UserError(msg)
        seen.add(n)


def _check_npy_header(f, size: int, name: str) -> None:
    """Refuse an .npy whose header declares more data than the file holds (a crafted
    shape would otherwise make numpy allocate it)."""
    start = f.tell()
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_2_0 if version >= (2, 0) else np.lib.format.read_array_header_1_0
    shape, _fortran, dtype = read_header(f)
    needed, available = math.prod(shape) * dtype.itemsize, size - (f.tell() - start)
    if needed > available:
        msg = (
            f"{name}: the header declares shape {shape} of {dtype} ({needed} bytes), "
                        f"but the file holds {available} bytes after its header"
        )
        raise UserError(msg)
    f.seek(start)


def _load_npz(p: Path) -> Dict[str, np.ndarray]:
    with np.load(p, allow_pickle=False) as z:
        for info in z.zip.infolist():
            with z.zip.open(info) as member:
                _check_npy_header(member, info.file_size, f"{p}: {info.filename}")
        return {k: z[k] for k in z.files}


def load_trajectory(path: str, signals: Optional[List[str]]):
    """Read TRAJ: .npy (2-D with --signals, or structured), .npz, .csv, or - (CSV on stdin)."""
    if path == "-":
        return _read_csv(sys.stdin, "stdin")
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".csv", ".npz", ".npy"):
        _input_file(p, "trajectory file")
        msg = f"{path}: unknown format {suffix!r}; use .npy, .npz, .csv or - for CSV on stdin"
        raise UserError(msg)
    _input_file(p, "trajectory file", streams_ok=suffix == ".csv")
    try:
        if suffix == ".csv":
            with open(p, encoding="utf-8") as f:
                return _read_csv(f, path)
        if suffix == ".npz":
            return _load_npz(p)
        with open(p, "rb") as f:
            _check_npy_header(f, os.fstat(f.fileno()).st_size, path)
            a = np.load(f, allow_pickle=False)
        if a.dtype.names is not None:
            return a
        if signals is None:
            msg = f"{path}: a plain .npy array needs --signals naming its columns, e.g. --signals x,v"
            raise UserError(msg)
        if a.ndim == 1 and len(signals) == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] != len(signals):
            msg = f"{path}: array of shape {a.shape} does not have the {len(signals)} columns {signals}"
            raise UserError(msg)
        return {name: a[:, i] for i, name in enumerate(signals)}
    except UserError:
        raise
    except UnicodeDecodeError as err:
        msg = f"{path}: not UTF-8 text (byte {err.start})"
        raise UserError(msg) from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        msg = f"{path}: cannot read: {err}"
        raise UserError(msg) from None


def _save_npy(path: str, array: np.ndarray) -> None:
    """Write an .npy file.  A regular file (or a new one) is replaced atomically: a
    temporary file in the same folder, fsync, rename, with the permissions of the file
    it replaces or, for a new one, those the umask gives.  A FIFO or device is written
    into, never replaced; a directory is refused."""
    target = Path(os.path.realpath(path))  # through symlinks: replace what they point to
    try:
        st: Optional[os.stat_result] = target.stat()
    except FileNotFoundError:
        st = None
    except OSError as err:
        msg = f"cannot write {path}: {err.strerror}"
        raise UserError(msg) from None
    try:
        if st is not None and stat.S_ISDIR(st.st_mode):
            msg = f"cannot write {path}: it is a directory"
            raise UserError(msg)
        if st is not None and not stat.S_ISREG(st.st_mode):  # FIFO, device, socket: write into it
            data = io.BytesIO()
            np.save(data, array, allow_pickle=False)  # np.save seeks, which pipes cannot
            with open(target, "wb") as f:
                f.write(data.getbuffer())
            return
        if not target.parent.is_dir():
            msg = f"cannot write {path}: no directory {target.parent}"
            raise UserError(msg)
        mode = stat.S_IMODE(st.st_mode) if st is not None else 0o666 & ~_umask()
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.save(f, array, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, mode)
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as err:
        msg = f"cannot write {path}: {err.strerror or err}"
        raise UserError(msg) from None


def _umask() -> int:
    mask = os.umask(0o22)  # the only way to read it; set back at once (one thread here)
    os.umask(mask)
    return mask


def _number(x: float):
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def cmd_eval(args) -> int:
    signals = [s.strip() for s in args.signals.split(",")] if args.signals else None
    if signals is not None:
        if any(not name for name in signals):
            msg = f"--signals {args.signals!r} has an empty name"
            raise UserError(msg)
        _check_unique(signals, "--signals")
    # compile() checks --semantics, --temperature and --until together (a ValueError: exit 2).
    monitor = compile(_spec_text(args.spec), boundary=args.boundary, until=args.until, rho_max=args.rho_max,
                      semantics=args.semantics, temperature=args.temperature)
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
            msg = "--output needs one of --prefix, --suffix or --signal"
            raise UserError(msg)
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
    ev.add_argument("traj",
                    help="trajectory: .npy (2-D with --signals, or structured), .npz, .csv, or - for CSV on stdin")
    ev.add_argument("--signals", help="column names of a plain 2-D .npy array, e.g. x,v")
    group = ev.add_mutually_exclusive_group()
    for name in ("prefix", "suffix", "signal"):
        group.add_argument(f"--{name}", dest="series", action="store_const", const=name,
                           help=f"also output the {name} robustness at every step")
    ev.add_argument("--format", choices=("text", "json"), default="text")
    ev.add_argument("--output", metavar="FILE.npy", help="write the --prefix/--suffix/--signal series to an .npy file")
    ev.add_argument("--boundary", choices=("clip", "pad"), default="clip", help="end of trace handling (default clip)")
    ev.add_argument("--until", choices=("nonstrict", "strict"), default="nonstrict")
    ev.add_argument("--rho-max", type=float, default=math.inf,
                    help="robustness of true and empty windows (default inf)")
    ev.add_argument("--semantics", choices=("classical", "smooth"), default="classical",
                    help="min/max (default) or log-sum-exp soft min/max (needs --temperature)")
    ev.add_argument("--temperature", type=float, metavar="BETA",
                    help="inverse temperature of --semantics smooth, a finite number > 0")
    ev.add_argument("--check", action="store_true", help="exit with status 1 when the formula is violated")
    ev.set_defaults(run=cmd_eval)
    pa = sub.add_parser("parse", help="print the canonical form and the signals of a formula")
    pa.add_argument("spec", help="formula text or @FILE")
    pa.set_defaults(run=cmd_parse)
    return parser


# What a user's input can raise: each becomes one line on stderr and exit status 2.
USER_ERRORS = (UserError, ValueError, KeyError, TypeError, OSError, MemoryError, zipfile.BadZipFile)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except STLSyntaxError as err:  # the one message with more lines: the caret under the text
        print(f"stlrob: error: {err}", file=sys.stderr)
    except USER_ERRORS as err:
        print(f"stlrob: error: {_one_line(err)}", file=sys.stderr)
    return 2


def _one_line(err: BaseException) -> str:
    if isinstance(err, KeyError) and err.args:
        text = str(err.args[0])
    elif isinstance(err, MemoryError):
        text = f"out of memory{': ' + str(err) if str(err) else ''}"
    elif isinstance(err, OSError) and err.strerror:
        text = f"{err.filename}: {err.strerror}" if err.filename else err.strerror
    else:
        text = str(err) or type(err).__name__
    return " ".join(text.split())


if __name__ == "__main__":
    sys.exit(main())
