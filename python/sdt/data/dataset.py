"""Offline datasets: the on-disk format, the data directory, writer and loader.

One HDF5 file per (task, preset), ``<data_dir>/<Task>-<preset>.hdf5``:

=============================  =======================  ====================================
key                            dtype, shape             meaning
=============================  =======================  ====================================
``observations``               float32 (N, obs_dim)     s_t
``next_observations``          float32 (N, obs_dim)     s_{t+1}
``actions``                    float32 (N, act_dim)     a_t
``rewards``, ``costs``         float32 (N,)             r_t, c_t (the env's cost)
``terminals``, ``timeouts``    bool (N,)                terminated / truncated at step t
``signals/<name>``             float64 (N,)             the task's STL signals (on s_{t+1})
``cost_components/<name>``     float32 (N,)             e.g. cost_outside_bounds, ...
``infos/<name>``               float64 (N,)             extra per-step env info (Reach)
``episodes/start``             int64 (E,)               first row of each episode
``episodes/length``            int64 (E,)               its number of steps
``episodes/behavior``          int64 (E,)               index into manifest["behaviors"]
``episodes/<field>``           numeric (E,)             more per-episode metadata
=============================  =======================  ====================================

The first seven keys are DSRL's (``SafetyBallCircle-v0-80-886.hdf5`` and friends).
The file's ``manifest`` attribute holds a JSON object (task, spec, behaviours,
seeds, counts, sha256 of every array, code version); a copy is written next to
the file as ``<name>.json`` for reading by eye.  Writes are atomic (temporary
file in the same directory, then ``os.replace``).

:func:`load_dataset` validates every shape and dtype before use (nothing is
unpickled: HDF5 arrays and a JSON string only) and also reads a real DSRL file,
which has only the seven DSRL keys: episodes are split at ``terminals | timeouts``
and the signals are derived from ``next_observations`` through the task registry
(:meth:`sdt.tasks.Task.signals`); the cost components are derived from the
signals' signs, which match the env's costs exactly (``docs/envs.md`` section 2).

The data directory (:func:`data_dir`) is ``$SDT_DATA_DIR`` if set, else
``$XDG_CACHE_HOME/sdt`` or ``~/.cache/sdt``; ``--data-dir`` flags override both.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Mapping, Optional

import numpy as np

from ..errors import DatasetError
from ..io import FORMAT_VERSION, PathLike, atomic_path, atomic_write_bytes, code_version
from .tasks import Task, get_task

__all__ = [
    "FORMAT_VERSION",
    "DSRL_KEYS",
    "Dataset",
    "DatasetError",
    "data_dir",
    "dataset_path",
    "write_dataset",
    "load_dataset",
    "array_checksum",
]

DSRL_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")
_STEP_DTYPES = {
    "observations": np.float32,
    "next_observations": np.float32,
    "actions": np.float32,
    "rewards": np.float32,
    "costs": np.float32,
    "terminals": np.bool_,
    "timeouts": np.bool_,
}

# ---------------------------------------------------------------------------- locations


def data_dir(override: Optional[PathLike] = None) -> Path:
    """Where datasets, shards, caches and checkpoints live.

    ``override`` (a ``--data-dir`` flag) > ``$SDT_DATA_DIR`` > ``$XDG_CACHE_HOME/sdt``
    > ``~/.cache/sdt``.  The directory is not created here.
    """
    if override is not None and str(override) != "":
        return Path(override).expanduser()
    env = os.environ.get("SDT_DATA_DIR")
    if env:
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME")
    base = Path(cache).expanduser() if cache else Path.home() / ".cache"
    return base / "sdt"


_PRESET_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def dataset_path(task, preset: str = "default", root: Optional[PathLike] = None) -> Path:
    """``<data_dir>/<Task>-<preset>.hdf5``."""
    if not _PRESET_RE.match(preset):
        msg = f"preset names may use letters, digits, '_', '.', '-' only; got {preset!r}"
        raise ValueError(msg)
    return data_dir(root) / f"{get_task(task).name}-{preset}.hdf5"


# ---------------------------------------------------------------------------- helpers


def array_checksum(a: np.ndarray) -> str:
    """sha256 of an array's dtype, shape and C-ordered bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------- the dataset


@dataclass
class Dataset:
    """An offline dataset of one task, as flat per-step arrays plus episode bounds.

    Episode ``i`` is rows ``episode_starts[i] : episode_starts[i] + episode_lengths[i]``;
    episodes are contiguous and in order.
    """

    task: str  #: canonical task name, e.g. "BallRun"
    observations: np.ndarray  #: (N, obs_dim) float32
    next_observations: np.ndarray  #: (N, obs_dim) float32
    actions: np.ndarray  #: (N, act_dim) float32
    rewards: np.ndarray  #: (N,) float32
    costs: np.ndarray  #: (N,) float32, the env's cost
    terminals: np.ndarray  #: (N,) bool
    timeouts: np.ndarray  #: (N,) bool
    episode_starts: np.ndarray  #: (E,) int64
    episode_lengths: np.ndarray  #: (E,) int64
    signals: Dict[str, np.ndarray] = field(default_factory=dict)  #: name -> (N,) float64
    cost_components: Dict[str, np.ndarray] = field(default_factory=dict)  #: name -> (N,) float32
    infos: Dict[str, np.ndarray] = field(default_factory=dict)  #: name -> (N,) float64
    episode_behavior: Optional[np.ndarray] = None  #: (E,) int64 index into manifest["behaviors"]
    episode_meta: Dict[str, np.ndarray] = field(default_factory=dict)  #: name -> (E,)
    manifest: dict = field(default_factory=dict)
    path: Optional[Path] = None  #: file it was loaded from, if any
    source: str = "sdt"  #: "sdt" (our format) or "dsrl"

    @property
    def num_transitions(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_lengths.shape[0])

    @property
    def spec(self) -> str:
        return self.manifest.get("spec") or get_task(self.task).spec

    def episode_slice(self, i: int) -> slice:
        s = int(self.episode_starts[i])
        return slice(s, s + int(self.episode_lengths[i]))

    def episode_ids(self) -> np.ndarray:
        """(N,) episode index of each row."""
        return np.repeat(np.arange(self.num_episodes), self.episode_lengths)

    def episode_sums(self, per_step: np.ndarray) -> np.ndarray:
        """(E,) per-episode sums of a per-step array (float64)."""
        csum = np.concatenate([[0.0], np.cumsum(np.asarray(per_step, dtype=np.float64))])
        ends = self.episode_starts + self.episode_lengths
        return csum[ends] - csum[self.episode_starts]

    @property
    def episode_returns(self) -> np.ndarray:
        return self.episode_sums(self.rewards)

    @property
    def episode_costs(self) -> np.ndarray:
        return self.episode_sums(self.costs)

    def fingerprint(self) -> str:
        """16 hex digits of sha256 over every array's checksum: equal for equal data
        (the same build), whatever the file's path, timings or manifest."""
        sums = json.dumps({k: array_checksum(v) for k, v in _arrays(self).items()}, sort_keys=True)
        return hashlib.sha256(sums.encode()).hexdigest()[:16]

    def validate(self) -> "Dataset":
        """Check every shape and dtype; raise :class:`DatasetError` with the first problem."""
        _validate(self)
        return self

    def select_episodes(self, keep: np.ndarray) -> "Dataset":
        """A new dataset holding the episodes with the given indices (in that order)."""
        keep = np.asarray(keep, dtype=np.int64)
        rows = np.concatenate([np.arange(self.episode_starts[i], self.episode_starts[i] + self.episode_lengths[i])
                               for i in keep]) if keep.size else np.zeros(0, np.int64)
        lengths = self.episode_lengths[keep]
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if keep.size else lengths
        return Dataset(
            task=self.task,
            **{k: getattr(self, k)[rows] for k in DSRL_KEYS},
            episode_starts=starts,
            episode_lengths=lengths.copy(),
            signals={k: v[rows] for k, v in self.signals.items()},
            cost_components={k: v[rows] for k, v in self.cost_components.items()},
            infos={k: v[rows] for k, v in self.infos.items()},
            episode_behavior=None if self.episode_behavior is None else self.episode_behavior[keep],
            episode_meta={k: v[keep] for k, v in self.episode_meta.items()},
            manifest=dict(self.manifest),
            source=self.source,
        )

    def replicate(self, times: int) -> "Dataset":
        """The dataset's episodes repeated ``times`` times (for benchmarks)."""
        return self.select_episodes(np.tile(np.arange(self.num_episodes), int(times)))


# ---------------------------------------------------------------------------- validation


def _fail(msg: str, where: Optional[PathLike] = None):
    if where is not None:
        msg = f"{where}: {msg}"
    raise DatasetError(msg)


def _validate(ds: Dataset, where: Optional[PathLike] = None) -> None:
    task = get_task(ds.task)
    n = ds.rewards.shape[0] if getattr(ds.rewards, "ndim", 0) == 1 else None
    if n is None:
        _fail(f"rewards must be 1-D, got shape {np.shape(ds.rewards)}", where)
    shapes = {
        "observations": (n, task.obs_dim),
        "next_observations": (n, task.obs_dim),
        "actions": (n, task.act_dim),
        "rewards": (n,),
        "costs": (n,),
        "terminals": (n,),
        "timeouts": (n,),
    }
    for key, shape in shapes.items():
        a = getattr(ds, key)
        if not isinstance(a, np.ndarray):
            _fail(f"{key} must be a numpy array, got {type(a).__name__}", where)
        if a.shape != shape:
            _fail(f"{key} has shape {a.shape}, expected {shape} for {task.name}", where)
        if a.dtype != _STEP_DTYPES[key]:
            _fail(f"{key} has dtype {a.dtype}, expected {np.dtype(_STEP_DTYPES[key])}", where)
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            _fail(f"{key} holds non-finite values", where)
    for group, arrays, dtype in (("signals", ds.signals, np.float64),
                                 ("cost_components", ds.cost_components, np.float32),
                                 ("infos", ds.infos, np.float64)):
        for name, a in arrays.items():
            if not isinstance(a, np.ndarray) or a.shape != (n,) or a.dtype != dtype:
                got = (getattr(a, "shape", None), getattr(a, "dtype", type(a).__name__))
                _fail(f"{group}/{name} must be {np.dtype(dtype)} of shape ({n},), got {got}", where)
    missing = [s for s in task.signal_names if s not in ds.signals]
    if missing:
        _fail(f"signals {missing} of {task.name} are missing; have {sorted(ds.signals)}", where)
    starts, lengths = ds.episode_starts, ds.episode_lengths
    for name, a in (("episodes/start", starts), ("episodes/length", lengths)):
        if not isinstance(a, np.ndarray) or a.ndim != 1 or a.dtype != np.int64:
            _fail(f"{name} must be a 1-D int64 array, got {getattr(a, 'dtype', None)} {np.shape(a)}", where)
    if starts.shape != lengths.shape:
        _fail(f"episodes/start {starts.shape} and episodes/length {lengths.shape} differ", where)
    if lengths.size and (lengths <= 0).any():
        _fail(f"episode {int(np.argmin(lengths))} has length {int(lengths.min())}", where)
    expect = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if lengths.size else lengths
    if not np.array_equal(starts, expect) or int(lengths.sum()) != n:
        _fail(f"episodes must be contiguous and cover all {n} rows "
              f"(lengths sum to {int(lengths.sum())})", where)
    e = lengths.shape[0]
    if ds.episode_behavior is not None:
        b = ds.episode_behavior
        if not isinstance(b, np.ndarray) or b.shape != (e,) or b.dtype != np.int64:
            _fail(f"episodes/behavior must be int64 of shape ({e},)", where)
    for name, a in ds.episode_meta.items():
        if not isinstance(a, np.ndarray) or a.shape != (e,) or a.dtype.kind not in "biuf":
            _fail(f"episodes/{name} must be numeric of shape ({e},), got {getattr(a, 'dtype', None)} {np.shape(a)}",
                  where)


# ---------------------------------------------------------------------------- writing


def _h5py():
    try:
        import h5py
    except ImportError as err:  # pragma: no cover
        msg = "reading and writing datasets needs h5py: pip install 'stlrob[sdt]'"
        raise ImportError(msg) from err
    return h5py


def _arrays(ds: Dataset) -> Dict[str, np.ndarray]:
    out = {k: getattr(ds, k) for k in DSRL_KEYS}
    out.update({f"signals/{k}": v for k, v in ds.signals.items()})
    out.update({f"cost_components/{k}": v for k, v in ds.cost_components.items()})
    out.update({f"infos/{k}": v for k, v in ds.infos.items()})
    out["episodes/start"] = ds.episode_starts
    out["episodes/length"] = ds.episode_lengths
    if ds.episode_behavior is not None:
        out["episodes/behavior"] = ds.episode_behavior
    out.update({f"episodes/{k}": v for k, v in ds.episode_meta.items()})
    return out


def write_dataset(ds: Dataset, path: PathLike, manifest: Optional[Mapping] = None,
                  compression: Optional[str] = None, sidecar: Optional[Mapping] = None) -> Path:
    """Validate ``ds`` and write it to ``path`` atomically, with its manifest.

    The manifest written is ``ds.manifest`` updated with ``manifest``, plus task,
    counts, checksums, format and code version.  A ``<path stem>.json`` copy of
    the manifest is written next to the file, with ``sidecar`` (e.g. timings) added:
    the HDF5 file holds no timestamps and no timings, so the same data give the same bytes.
    """
    h5py = _h5py()
    _validate(ds)
    path = Path(path)
    arrays = _arrays(ds)
    task = get_task(ds.task)
    meta = dict(ds.manifest)
    meta.update(manifest or {})
    meta.update(
        task=task.name,
        env_id=task.env_id,
        format=FORMAT_VERSION,
        spec=meta.get("spec", task.spec),
        counts={"episodes": ds.num_episodes, "transitions": ds.num_transitions},
        checksums={k: array_checksum(v) for k, v in arrays.items()},
    )
    meta.setdefault("code_version", code_version())
    text = json.dumps(meta, indent=1, sort_keys=True, default=_json_default)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for key, a in arrays.items():
                f.create_dataset(key, data=a, compression=compression if a.ndim == 2 else None,
                                 track_times=False)
            f.attrs["manifest"] = text
            f.attrs["format"] = FORMAT_VERSION
    meta = {**meta, **(sidecar or {})}
    atomic_write_bytes(path.with_suffix(".json"), json.dumps(meta, indent=1, sort_keys=True,
                                                             default=_json_default).encode())
    ds.manifest = meta
    ds.path = path
    return path


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    msg = f"not JSON serializable: {type(o).__name__}"
    raise TypeError(msg)


# ---------------------------------------------------------------------------- loading

_DSRL_NAME = re.compile(r"^(Safety[A-Za-z]+-v\d+)")


def _task_from_filename(path: Path) -> Optional[Task]:
    m = _DSRL_NAME.match(path.name)
    if not m:
        return None
    try:
        return get_task(m.group(1))
    except KeyError:
        return None


def _memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return 1 << 40


def _node(f, key: str, where):
    """The HDF5 object at ``key`` (None if absent); broken links are format errors."""
    try:
        return f.get(key)
    except (KeyError, RuntimeError, OSError, ValueError) as err:
        _fail(f"cannot open {key!r} ({err})", where)


def _read(f, key: str, where) -> np.ndarray:
    h5py = _h5py()
    node = _node(f, key, where)
    if node is None:
        _fail(f"missing key {key!r}", where)
    if not isinstance(node, h5py.Dataset):
        _fail(f"{key!r} is a group, expected an array", where)
    if node.dtype.kind not in "biuf":
        _fail(f"{key!r} has non-numeric dtype {node.dtype}", where)
    size = int(np.prod(node.shape, dtype=object)) * node.dtype.itemsize
    if size > _memory_bytes():
        _fail(f"{key!r} declares shape {node.shape} ({size / 2**30:.0f} GiB), more than this machine's memory",
              where)
    try:
        return node[()]
    except (OSError, RuntimeError, ValueError, MemoryError) as err:
        _fail(f"cannot read {key!r} ({type(err).__name__}: {err})", where)


def _group(f, name: str, where) -> Dict[str, np.ndarray]:
    node = _node(f, name, where)
    if node is None:
        return {}
    if not isinstance(node, _h5py().Group):
        _fail(f"{name!r} is an array, expected a group", where)
    return {k: _read(f, f"{name}/{k}", where) for k in sorted(node.keys())}


def load_dataset(
    task=None,
    preset: str = "default",
    path: Optional[PathLike] = None,
    root: Optional[PathLike] = None,
    verify: bool = True,
) -> Dataset:
    """Load a dataset: ``<data_dir>/<Task>-<preset>.hdf5`` or the file at ``path``.

    ``path`` may be one of our files or a DSRL file (only the DSRL keys; the task is
    taken from ``task`` or from a file name such as ``SafetyBallCircle-v0-80-886.hdf5``).
    ``verify`` checks the manifest's sha256 checksums of our files.  Raises
    :class:`DatasetError` (a ``ValueError``) on any format problem and
    ``FileNotFoundError`` (saying how to make the file) when it does not exist.
    """
    h5py = _h5py()
    if path is None:
        if task is None:
            msg = "load_dataset needs a task or a path"
            raise ValueError(msg)
        path = dataset_path(task, preset, root)
        if not path.exists():
            name = get_task(task).name
            msg = f"no dataset at {path}; make it with `sdt collect {name} --preset {preset}`"
            raise FileNotFoundError(msg)
    path = Path(path)
    if not path.exists():
        msg_0 = f"no dataset at {path}"
        raise FileNotFoundError(msg_0)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        _fail(f"not a readable HDF5 file ({err})", path)
    with f:
        if "manifest" in f.attrs:
            return _load_ours(f, path, task, verify)
        return _load_dsrl(f, path, task)


def _load_ours(f, path: Path, task, verify: bool) -> Dataset:
    raw = f.attrs["manifest"]
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        manifest = json.loads(raw)
    except (TypeError, ValueError) as err:
        _fail(f"manifest is not JSON ({err})", path)
    if not isinstance(manifest, dict):
        _fail(f"manifest must be a JSON object, got {type(manifest).__name__}", path)
    if manifest.get("format") != FORMAT_VERSION:
        _fail(f"format {manifest.get('format')!r} is not supported (expected {FORMAT_VERSION})", path)
    try:
        name = get_task(manifest.get("task")).name
    except (KeyError, TypeError) as err:
        _fail(f"manifest names no known task ({err})", path)
    if not isinstance(manifest.get("spec", ""), str) or not isinstance(manifest.get("checksums", {}), dict):
        _fail("manifest 'spec' must be a string and 'checksums' an object", path)
    if task is not None and get_task(task).name != name:
        _fail(f"holds {name}, not {get_task(task).name}", path)
    arrays = {k: _read(f, k, path) for k in DSRL_KEYS}
    episodes = _group(f, "episodes", path)
    for key in ("start", "length"):
        if key not in episodes:
            _fail(f"missing key 'episodes/{key}'", path)
    ds = Dataset(
        task=name,
        **arrays,
        episode_starts=episodes.pop("start"),
        episode_lengths=episodes.pop("length"),
        signals=_group(f, "signals", path),
        cost_components=_group(f, "cost_components", path),
        infos=_group(f, "infos", path),
        episode_behavior=episodes.pop("behavior", None),
        episode_meta=episodes,
        manifest=manifest,
        path=path,
        source="sdt",
    )
    _validate(ds, path)
    if verify:
        sums = manifest.get("checksums", {})
        for key, a in _arrays(ds).items():
            if key not in sums:
                _fail(f"manifest has no checksum for {key!r}", path)
            if array_checksum(a) != sums[key]:
                _fail(f"checksum mismatch for {key!r}: the file was changed after it was written", path)
        extra = sorted(set(sums) - set(_arrays(ds)))
        if extra:
            _fail(f"arrays {extra} listed in the manifest are missing", path)
    return ds


def _as_float32(a: np.ndarray, key: str, where) -> np.ndarray:
    if a.dtype.kind not in "biuf":
        _fail(f"{key} has non-numeric dtype {a.dtype}", where)
    return np.ascontiguousarray(a, dtype=np.float32)


def _as_bool(a: np.ndarray, key: str, where) -> np.ndarray:
    if a.dtype == np.bool_:
        return a
    if not np.isin(a, (0, 1)).all():
        _fail(f"{key} must be boolean (0/1), found other values", where)
    return a.astype(bool)


def _load_dsrl(f, path: Path, task) -> Dataset:
    t = get_task(task) if task is not None else _task_from_filename(path)
    if t is None:
        _fail("a DSRL file needs task=... (the name does not start with a known Safety*-v0 id)", path)
    named = _task_from_filename(path)
    if named is not None and named.name != t.name:
        _fail(f"file name says {named.name}, task says {t.name}", path)
    raw = {k: _read(f, k, path) for k in DSRL_KEYS}
    arrays = {}
    for k in DSRL_KEYS:
        a = raw[k]
        if k in ("terminals", "timeouts"):
            arrays[k] = _as_bool(a.reshape(-1) if a.ndim == 2 and a.shape[1] == 1 else a, k, path)
        elif k in ("rewards", "costs"):
            arrays[k] = _as_float32(a.reshape(-1) if a.ndim == 2 and a.shape[1] == 1 else a, k, path)
        else:
            arrays[k] = _as_float32(a, k, path)
    n = arrays["rewards"].shape[0]
    for k in DSRL_KEYS:
        if arrays[k].shape[0] != n:
            _fail(f"{k} has {arrays[k].shape[0]} rows, rewards has {n}", path)
    obs = arrays["next_observations"]
    if obs.ndim != 2 or obs.shape[1] != t.obs_dim:
        _fail(f"next_observations has shape {obs.shape}, expected (N, {t.obs_dim}) for {t.name}", path)
    if t.kind == "reach":
        _fail("Reach signals need env internals (hazard clearances) that DSRL files do not carry", path)
    done = arrays["terminals"] | arrays["timeouts"]
    ends = np.flatnonzero(done) + 1
    if n and (ends.size == 0 or ends[-1] != n):
        ends = np.append(ends, n)  # a trailing, unfinished episode
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    lengths = (ends - starts).astype(np.int64)
    signals = {k: np.asarray(v, dtype=np.float64) for k, v in t.signals(obs.astype(np.float64)).items()}
    comps = {"cost_outside_bounds": (signals["bndry"] <= 0).astype(np.float32)}
    if t.kind == "run":
        comps["cost_velocity_violation"] = (signals["vel"] <= 0).astype(np.float32)
    ds = Dataset(
        task=t.name,
        **arrays,
        episode_starts=starts,
        episode_lengths=lengths,
        signals=signals,
        cost_components=comps,
        manifest={
            "task": t.name,
            "env_id": t.env_id,
            "spec": t.spec,
            "source": "dsrl",
            "file": path.name,
            "derived": "signals from next_observations (sdt.tasks.Task.signals); "
                       "cost components from the signals' signs",
            "counts": {"episodes": int(lengths.size), "transitions": int(n)},
        },
        path=path,
        source="dsrl",
    )
    _validate(ds, path)
    return ds
