"""The compiled monitor: robustness signal, prefix, suffix, batches and streaming."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from . import ast, taint
from .compiler import describe, lower
from .parser import parse

try:
    from . import _core
except ImportError as err:  # pragma: no cover - only without a build
    msg = (
        "stlrob's compiled module stlrob._core is missing: build it with `pip install .` "
        "(or `pip install --no-build-isolation -e . -Ceditable.rebuild=true` for development)"
    )
    raise ImportError(msg) from err

Trajectory = Union[np.ndarray, Mapping, Sequence]
_SIGNAL, _SUFFIX, _PREFIX, _ROBUSTNESS = _core.What.SIGNAL, _core.What.SUFFIX, _core.What.PREFIX, _core.What.ROBUSTNESS
_BOUNDARIES = ("clip", "pad")
_UNTILS = ("nonstrict", "strict")
_NANS = ("error", "propagate")
_SEMANTICS = ("classical", "smooth")


class Monitor:
    """A formula compiled for fixed options.  Build one with `stlrob.compile`.

    Trajectories are a (T, len(signals)) array whose columns follow `signals`, a mapping
    of signal name to 1-D array, or a NumPy structured array with named fields.
    """

    def __init__(self, formula, signals=None, boundary="clip", until="nonstrict", rho_max=math.inf, nan="error",
                 semantics="classical", temperature=None):
        self.formula: ast.Formula = parse(formula)
        temperature = _temperature(semantics, temperature, until)
        if boundary not in _BOUNDARIES:
            msg = f"boundary must be one of {_BOUNDARIES}, got {boundary!r}"
            raise ValueError(msg)
        if until not in _UNTILS:
            msg = f"until must be one of {_UNTILS}, got {until!r}"
            raise ValueError(msg)
        if nan not in _NANS:
            msg = f"nan must be one of {_NANS}, got {nan!r}"
            raise ValueError(msg)
        rho_max = float(rho_max)
        if not rho_max > 0:
            msg = f"rho_max must be positive (it may be inf), got {rho_max}"
            raise ValueError(msg)
        needed = self.formula.signals()
        if signals is None:
            signals = needed
        else:
            signals = tuple(signals)
            missing = [s for s in needed if s not in signals]
            if missing:
                msg = f"the formula uses signals {missing} that are not in signals={list(signals)}"
                raise KeyError(msg)
            if len(set(signals)) != len(signals):
                msg = f"duplicate names in signals={list(signals)}"
                raise ValueError(msg)
        self.signals: Tuple[str, ...] = signals
        self.boundary, self.until, self.rho_max, self.nan = boundary, until, rho_max, nan
        self.semantics, self.temperature = semantics, temperature
        smooth = semantics == "smooth"
        program = lower(self.formula, signals, rho_max, until == "strict", smooth=smooth)
        self._labels = program.labels
        propagate = nan == "propagate"
        self._core = _core.Monitor(program.nodes, len(signals), _BOUNDARIES.index(boundary), until == "strict", rho_max,
                                   check_nan=not propagate, temperature=temperature if smooth else 0.0)
        # nan="propagate": the values come from the engine without NaN checks (NaNs read
        # as 0); the taint monitor says which outputs depend on a NaN (stlrob/taint.py).
        self._taint: Optional[Monitor] = None
        if propagate:
            formula, predicates = taint.taint_formula(self.formula, boundary, until)
            if predicates:
                self._taint = Monitor(formula, taint.signal_names(len(predicates)), boundary)
                self._masks = taint.nan_masks(predicates, signals)
                self._mask_row = taint.nan_mask_row(predicates, signals)

    def __repr__(self) -> str:
        nan = "" if self.nan == "error" else f", nan={self.nan!r}"
        smooth = "" if self.semantics == "classical" else f", semantics='smooth', temperature={self.temperature}"
        return (f"Monitor({str(self.formula)!r}, signals={self.signals}, boundary={self.boundary!r}, "
                f"until={self.until!r}, rho_max={self.rho_max}{nan}{smooth})")

    # ------------------------------------------------------------------ one trajectory
    def signal(self, traj: Trajectory) -> np.ndarray:
        """rho(phi, t) on the whole trajectory, for every t: shape (T,)."""
        return self._run(_SIGNAL, traj)

    def suffix(self, traj: Trajectory) -> np.ndarray:
        """suffix[t] = rho(s_t..s_{T-1}, 0, phi) for every t: shape (T,)."""
        return self._run(_SUFFIX, traj)

    def prefix(self, traj: Trajectory) -> np.ndarray:
        """prefix[t] = rho(s_0..s_t, 0, phi) for every t: shape (T,)."""
        return self._run(_PREFIX, traj)

    def robustness(self, traj: Trajectory) -> float:
        """rho(phi, 0) on the whole trajectory."""
        return float(self._run(_SIGNAL, traj)[0])

    def satisfied(self, traj: Trajectory) -> bool:
        """Whether the robustness at t=0 is positive."""
        return self.robustness(traj) > 0

    def online(self) -> "OnlineMonitor":
        """A streaming monitor: push samples one at a time, get the prefix robustness."""
        if self.semantics != "classical":
            msg = "online() streams the classical semantics only; for the smooth semantics use prefix()"
            raise ValueError(msg)
        return OnlineMonitor(self) if self._taint is None else _PropagatingOnlineMonitor(self)

    # ------------------------------------------------------------------ batches
    def signal_batch(self, trajs, lengths=None, threads: Optional[int] = None):
        """`signal` of many trajectories; see `suffix_batch`."""
        return self._batch(_SIGNAL, trajs, lengths, threads)

    def suffix_batch(self, trajs, lengths=None, threads: Optional[int] = None):
        """Suffixes of many trajectories, bit-identical to one-by-one calls.

        `trajs` is either a list of trajectories (returns a list of arrays), or the rows
        of all trajectories concatenated, (N, len(signals)) or a mapping/structured array
        of N rows, with `lengths` (episode lengths summing to N; returns an (N,) array).
        `threads`: worker threads (default: all cores); the GIL is released.
        """
        return self._batch(_SUFFIX, trajs, lengths, threads)

    def prefix_batch(self, trajs, lengths=None, threads: Optional[int] = None):
        """Prefixes of many trajectories; see `suffix_batch`."""
        return self._batch(_PREFIX, trajs, lengths, threads)

    def robustness_batch(self, trajs, lengths=None, threads: Optional[int] = None) -> np.ndarray:
        """rho(phi, 0) of each trajectory: shape (number of trajectories,)."""
        rows, lengths, _ = self._batch_rows(trajs, lengths)
        out = self._call(self._core.batch, _ROBUSTNESS, rows, lengths, _threads(threads, len(lengths)), offsets=lengths)
        if self._taint is not None:
            self._mask_batch(out, _ROBUSTNESS, rows, lengths, threads)
        return out

    # ------------------------------------------------------------------ gradients
    def vjp(self, traj: Trajectory, grad_output, which: str = "signal") -> np.ndarray:
        """Vector-Jacobian product: sum_t grad_output[t] * d out[t] / d traj, where `out` is
        `signal`, `suffix`, `prefix` (grad_output shaped (T,)) or `robustness` (a scalar).

        Returns a (T, len(signals)) float64 array in the columns of `signals`.  The
        gradient is exact wherever the output is differentiable, and a fixed subgradient
        at ties and kinks (docs/semantics.md#gradients); with semantics="smooth" the
        output is smooth in the samples (but for `abs` in predicates at 0).  A NaN in the trajectory raises
        ValueError, also with nan="propagate"."""
        what = _which(which)
        rows = self.rows(traj)
        grad = _grad_output(grad_output, which, len(rows))
        return self._call(self._core.vjp, what, rows, grad)

    def vjp_batch(self, trajs, grad_outputs, which: str = "signal", lengths=None, threads: Optional[int] = None):
        """`vjp` of many trajectories, bit-identical to one-by-one calls.

        Either `trajs` is a list of trajectories and `grad_outputs` a list of their
        grad_output (arrays, or scalars for "robustness"); returns a list of (T_i, n)
        arrays.  Or `trajs` holds the concatenated rows with `lengths`, and grad_outputs is
        one array of one value per row (one per trajectory for "robustness"); returns one
        (N, n) array.  `threads`: worker threads (default: all cores); the GIL is released.
        """
        what = _which(which)
        rows, lengths, as_list = self._batch_rows(trajs, lengths)
        starts = np.cumsum([0] + lengths)
        if as_list:
            if len(grad_outputs) != len(lengths):
                msg = f"{len(lengths)} trajectories but {len(grad_outputs)} grad_outputs"
                raise ValueError(msg)
            grad = np.zeros(len(rows))
            for e, g in enumerate(grad_outputs):
                grad[starts[e]:starts[e + 1]] = _grad_output(g, which, lengths[e], f" of trajectory {e}")
        elif which == "robustness":
            per_episode = _grad_output(np.asarray(grad_outputs, dtype=np.float64), "signal", len(lengths))
            grad = np.zeros(len(rows))
            grad[starts[:-1]] = per_episode
        else:
            grad = _grad_output(grad_outputs, which, len(rows))
        out = self._call(self._core.vjp_batch, what, rows, lengths, grad, _threads(threads, len(lengths)),
                         offsets=lengths)
        if as_list:
            return np.split(out, starts[1:-1])
        return out

    # ------------------------------------------------------------------ internals
    def rows(self, traj: Trajectory) -> np.ndarray:
        """The trajectory as a C-contiguous (T, len(signals)) float64 array."""
        return as_rows(traj, self.signals)

    def _run(self, what: int, traj: Trajectory) -> np.ndarray:
        rows = self.rows(traj)
        out = self._call(self._core.run, what, rows)
        if self._taint is not None:
            masks = self._masks(rows)
            if masks.any():
                out[self._taint._core.run(what, masks) > 0] = math.nan
        return out

    def _batch(self, what, trajs, lengths, threads):
        rows, lengths, as_list = self._batch_rows(trajs, lengths)
        out = self._call(self._core.batch, what, rows, lengths, _threads(threads, len(lengths)), offsets=lengths)
        if self._taint is not None:
            self._mask_batch(out, what, rows, lengths, threads)
        if as_list:
            return np.split(out, np.cumsum(lengths)[:-1])
        return out

    def _mask_batch(self, out, what, rows, lengths, threads):
        masks = self._masks(rows)
        if masks.any():
            out[self._taint._core.batch(what, masks, lengths, _threads(threads, len(lengths))) > 0] = math.nan

    def _batch_rows(self, trajs, lengths):
        if lengths is None:
            if isinstance(trajs, (np.ndarray, Mapping)):
                msg = "a concatenated batch needs lengths=[...]; pass a list of trajectories otherwise"
                raise ValueError(msg)
            parts = [self.rows(t) for t in trajs]
            if not parts:
                msg = "empty batch: no trajectories"
                raise ValueError(msg)
            lengths = [len(p) for p in parts]
            return np.ascontiguousarray(np.concatenate(parts, axis=0)), lengths, True
        lengths = _lengths(lengths)
        rows = self.rows(trajs)
        total = sum(lengths)  # Python integers: no wrap-around
        if total != len(rows):
            msg = f"lengths sum to {total} but the batch has {len(rows)} rows"
            raise ValueError(msg)
        return rows, lengths, False

    def _call(self, fn, *args, offsets=None):
        try:
            return fn(*args)
        except _core.NanError as err:
            _, node, index = err.args
            where = f"at index {index}"
            if offsets is not None:
                starts = np.cumsum([0] + list(offsets))
                episode = int(np.searchsorted(starts, index, side="right") - 1)
                where = f"at index {index - starts[episode]} of trajectory {episode} (row {index})"
            msg = f"NaN in {describe(self._labels[node])} {where}"
            raise ValueError(msg) from None


class OnlineMonitor:
    """Streaming prefix robustness: `push(sample)` returns rho(s_0..s_t, 0, phi)."""

    def __init__(self, monitor: Monitor):
        self.monitor = monitor
        self.signals = monitor.signals
        self._core = _core.Online(monitor._core)
        self._push = self._core.push

    def push(self, sample) -> float:
        """Add one sample (a sequence of len(signals) numbers in `signals` order, or a
        mapping of name to number) and return the robustness of the samples so far."""
        if type(sample) is not np.ndarray or sample.dtype != np.float64:  # noqa: E721 - fast path
            if isinstance(sample, Mapping):
                sample = _mapping_sample(sample, self.signals)
            else:
                sample = _numeric(_asarray(sample), "sample")
        try:
            return self._push(sample)
        except _core.NanError as err:
            _, node, index = err.args
            msg = f"NaN in {describe(self.monitor._labels[node])} at step {index}"
            raise ValueError(msg) from None

    def reset(self) -> None:
        """Forget all samples (start a new episode)."""
        self._core.reset()

    @property
    def steps(self) -> int:
        """Number of samples pushed since the last reset."""
        return self._core.steps

    @property
    def memory(self) -> int:
        """Number of doubles of state the monitor holds."""
        return self._core.memory

    @property
    def work(self) -> int:
        """Node positions computed since the last reset (a deterministic cost measure)."""
        return self._core.work


class _PropagatingOnlineMonitor(OnlineMonitor):
    """nan="propagate": the value monitor and the taint monitor side by side."""

    def __init__(self, monitor: Monitor):
        super().__init__(monitor)
        self._taint = _core.Online(monitor._taint._core)
        self._taint_push = self._taint.push
        self._mask_row = monitor._mask_row
        self._mask = np.zeros(len(monitor._taint.signals))

    def push(self, sample) -> float:
        if type(sample) is not np.ndarray or sample.dtype != np.float64:  # noqa: E721
            if isinstance(sample, Mapping):
                sample = _mapping_sample(sample, self.signals)
            else:
                sample = _numeric(_asarray(sample), "sample")
        value = self._push(sample)  # checks the shape; check_nan is off: no NaN error
        self._mask[:] = self._mask_row(sample.tolist())
        return math.nan if self._taint_push(self._mask) > 0 else value

    def reset(self) -> None:
        self._core.reset()
        self._taint.reset()

    @property
    def memory(self) -> int:
        """Number of doubles of state the monitor holds (value and taint monitors)."""
        return self._core.memory + self._taint.memory

    @property
    def work(self) -> int:
        """Node positions computed since the last reset (value and taint monitors)."""
        return self._core.work + self._taint.work


# ---------------------------------------------------------------------- gradients
_WHICH = {"signal": _SIGNAL, "suffix": _SUFFIX, "prefix": _PREFIX, "robustness": _SIGNAL}


def _which(which: str):
    if which not in _WHICH:
        msg = f"which must be one of {tuple(_WHICH)}, got {which!r}"
        raise ValueError(msg)
    return _WHICH[which]


def _grad_output(grad_output, which: str, rows: int, where: str = "") -> np.ndarray:
    """grad_output as a finite float64 array of one value per row; for "robustness" a
    finite scalar, placed at row 0 (robustness is signal[0])."""
    g = _asarray(grad_output)
    if g.dtype.kind not in "biuf":
        msg = f"grad_output{where} must hold numbers, got dtype {g.dtype}"
        raise TypeError(msg)
    g = np.asarray(g, dtype=np.float64)
    if which == "robustness":
        if g.ndim != 0:
            msg = f"grad_output{where} of robustness must be a scalar, got shape {g.shape}"
            raise ValueError(msg)
        scalar, g = float(g), np.zeros(rows)
        g[0] = scalar
    elif g.shape != (rows,):
        msg = f"grad_output{where} of {which} must have shape ({rows},), got {g.shape}"
        raise ValueError(msg)
    if not np.isfinite(g).all():
        index = int(np.flatnonzero(~np.isfinite(g))[0])
        msg = f"grad_output{where} must be finite; it is {g[index]} at index {index}"
        raise ValueError(msg)
    return np.ascontiguousarray(g)


def _temperature(semantics, temperature, until):
    """The inverse temperature beta of semantics="smooth" (a finite float > 0), or None."""
    if semantics not in _SEMANTICS:
        msg = f"semantics must be one of {_SEMANTICS}, got {semantics!r}"
        raise ValueError(msg)
    if semantics == "classical":
        if temperature is not None:
            msg = f"temperature applies to semantics='smooth' only, got temperature={temperature!r}"
            raise ValueError(msg)
        return None
    if temperature is None:
        msg = "semantics='smooth' needs temperature=beta, a finite number > 0 (the inverse temperature)"
        raise ValueError(msg)
    if isinstance(temperature, (bool, np.bool_)) or not isinstance(temperature, (int, float, np.integer, np.floating)):
        msg = f"temperature must be a finite number > 0, got {temperature!r}"
        raise ValueError(msg)
    beta = float(temperature)
    if not (math.isfinite(beta) and beta > 0):
        msg = f"temperature must be a finite number > 0, got {beta}"
        raise ValueError(msg)
    if until != "nonstrict":
        msg = f"semantics='smooth' is defined for until='nonstrict' only, got until={until!r}"
        raise ValueError(msg)
    return beta


# ---------------------------------------------------------------------- input normalization
def _threads(threads: Optional[int], episodes: int) -> int:
    """Worker threads: at most one per episode."""
    if threads is None:
        threads = max(1, os.cpu_count() or 1)
    elif isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        msg = f"threads must be a positive integer, got {threads!r}"
        raise ValueError(msg)
    return max(1, min(threads, episodes))


def _lengths(lengths) -> List[int]:
    """Episode lengths as Python integers (exact, whatever their dtype), all positive."""
    if isinstance(lengths, np.ndarray):
        if np.ma.is_masked(lengths):
            msg = "lengths must not be a masked array with masked entries"
            raise ValueError(msg)
        if lengths.ndim != 1 or not (np.issubdtype(lengths.dtype, np.integer) or lengths.dtype == object):
            msg = f"lengths must be a 1-D sequence of integers, got {lengths.dtype} with shape {lengths.shape}"
            raise TypeError(msg)
        items = lengths.tolist()
    else:
        items = list(lengths)
    out = []
    for e, n in enumerate(items):
        if isinstance(n, np.integer):
            n = int(n)
        if isinstance(n, bool) or not isinstance(n, int):
            msg = f"lengths must be integers; episode {e} has {n!r}"
            raise TypeError(msg)
        if n <= 0:
            msg = f"episode lengths must be positive; got {n} at episode {e}"
            raise ValueError(msg)
        out.append(n)
    return out


_F64 = np.dtype(np.float64)


def _asarray(x) -> np.ndarray:
    """np.asarray, except that the masked entries of a masked array become NaN (missing
    samples: an error by default, NaN outputs with nan="propagate")."""
    if isinstance(x, np.ma.MaskedArray):
        if x.dtype.kind not in "biuf":
            msg = f"a masked array must hold numbers, got dtype {x.dtype}"
            raise TypeError(msg)
        return np.ma.filled(x.astype(np.float64), np.nan)
    return np.asarray(x)


def _numeric(a: np.ndarray, what: str) -> np.ndarray:
    if a.dtype.kind not in "biuf":
        msg = f"{what} must hold numbers, got dtype {a.dtype}"
        raise TypeError(msg)
    return np.ascontiguousarray(a, dtype=np.float64)


def _mapping_sample(sample: Mapping, signals) -> np.ndarray:
    missing = [s for s in signals if s not in sample]
    if missing:
        msg = f"sample is missing signals {missing}; expected {list(signals)}"
        raise KeyError(msg)
    values = [math.nan if sample[s] is np.ma.masked else sample[s] for s in signals]  # masked: missing
    return _numeric(np.array(values), "sample")


def as_rows(traj: Trajectory, signals: Sequence[str]) -> np.ndarray:
    """Normalize a trajectory to a C-contiguous (T, len(signals)) float64 array."""
    if (type(traj) is np.ndarray and traj.dtype is _F64 and traj.ndim == 2 and traj.shape[1] == len(signals)
            and traj.shape[0] and traj.flags.c_contiguous):
        return traj  # already what the core takes (the checks below cost most of a short call)
    if isinstance(traj, np.ndarray) and traj.dtype.names is not None:
        traj = {name: traj[name] for name in traj.dtype.names}
    if isinstance(traj, Mapping):
        return _rows_from_mapping(traj, signals)
    try:
        a = _asarray(traj)
    except ValueError as err:
        msg = f"trajectory is not a rectangular array: {err}"
        raise ValueError(msg) from None
    if a.ndim == 1 and len(signals) == 1:
        a = a[:, None]
    if a.ndim != 2:
        msg = f"a trajectory array must be 2-D (T, {len(signals)}) with columns {list(signals)}, got shape {a.shape}"
        raise ValueError(msg)
    if a.shape[1] != len(signals):
        msg = f"trajectory has {a.shape[1]} columns but the monitor's signals are {list(signals)}"
        raise ValueError(msg)
    if a.shape[0] == 0:
        msg = "empty trajectory: it needs at least one sample"
        raise ValueError(msg)
    return _numeric(a, "trajectory")


def _rows_from_mapping(traj: Mapping, signals: Sequence[str]) -> np.ndarray:
    missing = [s for s in signals if s not in traj]
    if missing:
        msg = f"trajectory is missing signals {missing}; expected {list(signals)}, got {list(traj)}"
        raise KeyError(msg)
    columns: List[np.ndarray] = []
    for name in signals:
        col = _asarray(traj[name])
        if col.ndim != 1:
            msg = f"signal {name!r} must be 1-D, got shape {col.shape}"
            raise ValueError(msg)
        columns.append(_numeric(col, f"signal {name!r}"))
    if not columns:  # a formula without signals: take the length from any column
        if not traj:
            msg = "cannot tell the trajectory length: the formula has no signals and the mapping is empty"
            raise ValueError(msg)
        length = len(np.asarray(next(iter(traj.values()))))
        rows = np.zeros((length, 0))
    else:
        lengths = {len(c) for c in columns}
        if len(lengths) != 1:
            sizes = {name: len(c) for name, c in zip(signals, columns)}
            msg = f"signals have different lengths: {sizes}"
            raise ValueError(msg)
        rows = np.stack(columns, axis=1)
    if rows.shape[0] == 0:
        msg = "empty trajectory: it needs at least one sample"
        raise ValueError(msg)
    return np.ascontiguousarray(rows, dtype=np.float64)


def compile(formula, signals=None, boundary="clip", until="nonstrict", rho_max=math.inf,  # noqa: A001
            nan="error", semantics="classical", temperature=None) -> Monitor:
    """Compile a formula (text or Formula) into a Monitor.

    signals: column order of array trajectories (default: order of first appearance).
    boundary: "clip" (windows cut at the trace ends) or "pad" (trace extended with its
    end samples).  until: "nonstrict" (the paper's [t, t']) or "strict" (RTAMT's
    [t, t')).  rho_max: robustness of `true` and of empty windows (default inf).
    nan: "error" (a NaN in a used signal or made by a predicate's arithmetic raises
    ValueError) or "propagate" (every output that depends on one is NaN, the others are
    unchanged; docs/semantics.md).
    semantics: "classical" (min/max) or "smooth" (log-sum-exp soft min/max at the inverse
    temperature `temperature` = beta > 0, nonstrict until only; differentiable, within
    log(k)/beta of the classical value per window of k terms; docs/semantics.md).
    """
    return Monitor(formula, signals=signals, boundary=boundary, until=until, rho_max=rho_max, nan=nan,
                   semantics=semantics, temperature=temperature)
