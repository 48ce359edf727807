"""Where jobs run: worker processes on this machine, or tasks on a Ray cluster.

Both executors take a module-level function and a list of argument tuples, and yield
``(job index, value, error)`` in the order the jobs finish (``error`` is the job's
exception, or None), so that their caller (the experiment runner, the collector) writes
each result as it arrives and decides what a failure means.  The driver writes every
file; a job only computes.

Ray is optional (``pip install ".[ray]"``) and imported here only, only when
:class:`RayPool` is made.  This module lives in the data stage because collection uses it
too (:mod:`sdt.data.collect`); the runner (:mod:`sdt.experiments.runner`) is the other user.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Iterator, List, Optional, Sequence, Tuple

from ..errors import UserError

Outcome = Tuple[int, object, Optional[BaseException]]
RAY_INSTALL = 'pip install "stlrob[ray]" (from a checkout: pip install ".[ray]")'


def _exit_with(parent: int, poll: float = 1.0) -> None:
    """Runs in each worker: end this process once ``parent`` (the driver) is gone, so that a
    killed driver leaves no workers behind still training into its run directories."""

    def watch():
        while os.getppid() == parent:
            time.sleep(poll)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-driver", daemon=True).start()


class ProcessPool:
    """``workers`` spawned processes of this machine (spawn: safe beside torch threads);
    they exit within a second of the driver, however it ends (SIGKILL included)."""

    def __init__(self, workers: int):
        import multiprocessing as mp

        self.workers = max(1, int(workers))
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                         initializer=_exit_with, initargs=(os.getpid(),))

    def describe(self) -> str:
        return f"{self.workers} local worker process(es)"

    def map(self, fn: Callable, jobs: Sequence[tuple]) -> Iterator[Outcome]:
        futures = {self._pool.submit(fn, *job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            err = fut.exception()
            yield futures[fut], None if err else fut.result(), err

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _import_ray(local: bool):
    if "ray" not in sys.modules and local:
        # Ray's own switch (ray_constants.ENABLE_RAY_CLUSTER, read when ray is imported):
        # the local node's address is 127.0.0.1, so that a single-machine Ray listens on
        # loopback only.  (Where ray was imported before, its node address is the LAN's.)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError:
        msg = f"--ray needs Ray, which is not installed: {RAY_INSTALL}"
        raise UserError(msg) from None
    return ray


def _is_local(address: Optional[str]) -> bool:
    return address in (None, "", "local")


def init_ray(address: Optional[str] = None, num_cpus: Optional[int] = None):
    """The ``ray`` module, connected to the cluster at ``address`` (``host:port`` of its
    head, or ``auto``), or to a new local Ray on ``num_cpus`` CPUs (``address`` None, ""
    or "local") bound to the loopback interface.  A process already connected stays so."""
    ray = _import_ray(_is_local(address))
    if not ray.is_initialized():
        if _is_local(address):
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False)
        else:
            ray.init(address=address)
    return ray


class RayPool:
    """Each job a Ray task declaring ``num_cpus`` (and ``num_gpus``) for itself.

    ``address``: a running cluster (see :func:`init_ray`); None or "" starts a local Ray
    of ``local_cpus`` CPUs, so that ``local_cpus // num_cpus`` jobs run at once.  A task
    whose worker process dies is run again, up to ``max_retries`` times, by Ray."""

    def __init__(self, address: Optional[str] = None, local_cpus: Optional[int] = None, num_cpus: float = 1,
                 num_gpus: float = 0, max_retries: int = 3):
        self._started = not _import_ray(_is_local(address)).is_initialized()
        self.ray = init_ray(address, local_cpus)
        self.options = dict(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=max_retries)
        self.address = address

    def describe(self) -> str:
        res = self.ray.cluster_resources()
        where = "a local Ray" if _is_local(self.address) else f"the Ray cluster at {self.address}"
        gpus = f", {res.get('GPU', 0):g} GPUs" if res.get("GPU") else ""
        task = ", ".join(f"{k}={v:g}" for k, v in self.options.items() if k != "max_retries")
        return f"{where} ({res.get('CPU', 0):g} CPUs{gpus}; each task {task})"

    def put(self, obj):
        """``obj`` in the object store: pass the reference as a job argument, each task gets ``obj``."""
        return self.ray.put(obj)

    def map(self, fn: Callable, jobs: Sequence[tuple]) -> Iterator[Outcome]:
        ray = self.ray
        remote = ray.remote(fn).options(**self.options)
        refs = {remote.remote(*job): i for i, job in enumerate(jobs)}
        pending: List = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        yield refs[ref], ray.get(ref), None
                    except ray.exceptions.RayTaskError as err:  # the job raised: its own exception
                        yield refs[ref], None, getattr(err, "cause", None) or err
                    except ray.exceptions.RayError as err:  # its worker died more than max_retries times
                        yield refs[ref], None, err
        finally:
            for ref in pending:  # the caller stopped early (an error, Ctrl-C): stop the rest
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started:  # ours: disconnect (and stop the local Ray); one already connected stays
            self.ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
