"""Writing files atomically, reading checkpoints safely, and the version of the data code.

Every dataset, shard, cache, checkpoint, report and result is written through
:func:`atomic_path`: a temporary file beside the target, flushed to disk (fsync), given
the umask's permissions, then renamed over the target; on any error it is removed, so
readers never see a partial file.  A target that exists and is not a regular file (a
device, a FIFO) is written into directly, never replaced.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import os
import stat
import tempfile
import warnings
from pathlib import Path
from typing import Union

from .errors import CheckpointError

PathLike = Union[str, os.PathLike]


@contextlib.contextmanager
def atomic_path(path: PathLike):
    """Yield a file name to write; on success it replaces ``path`` atomically."""
    path = Path(path)
    with contextlib.suppress(FileNotFoundError):
        if not stat.S_ISREG(os.stat(path).st_mode):  # a device or FIFO: write into it
            yield str(path)
            return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_savez(path: PathLike, arrays: dict) -> None:
    """``np.savez`` of ``arrays`` (name -> array) to ``path`` atomically."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_torch_save(obj, path: PathLike) -> None:
    """``torch.save`` atomically."""
    import torch

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)


def load_checkpoint(path: PathLike, keys=()) -> dict:
    """A checkpoint read with ``weights_only=True`` (tensors and plain data; no code is
    ever unpickled); raises :class:`CheckpointError` for anything else, or when one of
    ``keys`` is missing."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    if not path.is_file():
        msg = f"no checkpoint at {path}"
        raise FileNotFoundError(msg)
    try:
        with warnings.catch_warnings():  # torch warns about odd pickles before it refuses them
            warnings.simplefilter("ignore")
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, ValueError, zipfile.BadZipFile,
            AttributeError, TypeError, KeyError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        msg = f"{path} is not a readable checkpoint ({first})"
        raise CheckpointError(msg) from None
    missing = [k for k in keys if not isinstance(ck, dict) or k not in ck]
    if not isinstance(ck, dict) or missing:
        msg = f"{path} is not a checkpoint of sdt train (missing {', '.join(missing) or 'a dict'})"
        raise CheckpointError(msg)
    return ck


# ---------------------------------------------------------------------------- code version

# The modules whose code determines the bytes of a collected dataset, by import name.
# A name that no longer resolves raises (so a renamed module cannot silently drop out),
# and the hash covers the modules' contents only (so a pure rename keeps the version).
DATA_MODULES = ("sdt.data.tasks", "sdt.data.envs", "sdt.data.behavior", "sdt.data.ppo", "sdt.data.episodes",
                "sdt.data.collect", "sdt.data.dataset")
FORMAT_VERSION = 1


def source_digest(modules=DATA_MODULES) -> str:
    """sha256 over the sorted sha256s of the modules' source files."""
    digests = []
    for name in modules:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.origin:
            msg = f"code_version: module {name} not found (renamed? update sdt.io.DATA_MODULES)"
            raise ImportError(msg)
        digests.append(hashlib.sha256(Path(spec.origin).read_bytes()).hexdigest())
    return hashlib.sha256("".join(sorted(digests)).encode()).hexdigest()


def code_version() -> dict:
    """Version of the code that generates data: package version, the git commit if the
    source tree is a checkout (read from ``.git`` without running git), and
    :func:`source_digest` of :data:`DATA_MODULES`."""
    out = {"source_sha256": source_digest()[:16], "format": FORMAT_VERSION}
    try:
        from importlib.metadata import version

        out["package"] = version("stlrob")
    except Exception:  # noqa: BLE001 - not installed: fine
        pass
    git = Path(__file__).resolve().parent.parent.parent / ".git"
    try:
        head = (git / "HEAD").read_text().strip()
        if head.startswith("ref: "):
            ref = git / head[5:]
            head = ref.read_text().strip() if ref.exists() else head
        out["git"] = head[:12]
    except OSError:
        pass
    return out
