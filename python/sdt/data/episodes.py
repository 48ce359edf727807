"""One episode recorder and one env worker pool, shared by collection, the behaviour
checks and evaluation.

:class:`EpisodeRecorder` keeps what one episode produced in the dataset's layout
(:mod:`sdt.data.dataset`); the task decides which info keys are kept
(:attr:`sdt.data.tasks.Task.cost_components`, :attr:`~sdt.data.tasks.Task.info_keys`).

:class:`EnvPool` runs environments of one task in worker processes.  Evaluation steps
many episodes in lock step (``reset``/``step`` by slot, the policy batched in the
parent); collection hands whole chunks of episodes to the workers (``map``).  With
``workers=0`` everything runs in this process.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from multiprocessing.connection import wait
from typing import Callable, Deque, Dict, Iterable, Iterator, List, Optional, Tuple

import numpy as np

from .tasks import Task, get_task


class EpisodeRecorder:
    """The record of one episode: start with the reset observation, then ``step``."""

    def __init__(self, task: Task, obs):
        self.task = task
        self.obs: List[np.ndarray] = [obs]  # s_0 .. s_T
        self.actions: List[np.ndarray] = []
        self.rewards: List[float] = []
        self.costs: List[float] = []  # the env's cost
        self.components: Dict[str, List[float]] = {k: [] for k in task.cost_components}
        self.infos: Dict[str, List[float]] = {k: [] for k in task.info_keys}
        self.terminated = self.truncated = False

    def step(self, action, next_obs, reward, terminated: bool, truncated: bool, info: dict) -> None:
        self.actions.append(action)
        self.obs.append(next_obs)
        self.rewards.append(reward)
        self.costs.append(info.get("cost", 0.0))
        for k, v in self.components.items():
            v.append(float(info.get(k, 0.0)))
        for k, v in self.infos.items():
            v.append(float(info[k]))
        self.terminated, self.truncated = bool(terminated), bool(truncated)

    @property
    def length(self) -> int:
        return len(self.rewards)

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def info_arrays(self, last: bool = False) -> Dict[str, np.ndarray]:
        """Info and cost-component series (float64), or only their last step."""
        both = {**self.components, **self.infos, "cost": self.costs}
        return {k: np.asarray(v[-1:] if last else v, dtype=np.float64) for k, v in both.items()}

    def signals(self, last: bool = False) -> Dict[str, np.ndarray]:
        """The task's signals on s_1..s_T (float64 observations), or on the last step."""
        nxt = np.asarray(self.obs[-1:] if last else self.obs[1:], dtype=np.float64)
        return self.task.signals(nxt, self.info_arrays(last) if self.task.info_keys else None)

    def relabel_cost(self, rule: str = "paper") -> np.ndarray:
        return self.task.relabel_cost(self.info_arrays(), rule=rule)

    def arrays(self) -> Dict[str, np.ndarray]:
        """The episode in the dataset's layout (keys of :func:`sdt.data.dataset.write_dataset`)."""
        n = self.length
        out = {
            "observations": np.asarray(self.obs[:-1], dtype=np.float32),
            "next_observations": np.asarray(self.obs[1:], dtype=np.float32),
            "actions": np.asarray(self.actions, dtype=np.float32),
            "rewards": np.asarray(self.rewards, dtype=np.float32),
            "costs": np.asarray(self.costs, dtype=np.float32),
            "terminals": np.zeros(n, dtype=bool),
            "timeouts": np.zeros(n, dtype=bool),
        }
        out["terminals"][-1] = self.terminated
        out["timeouts"][-1] = self.truncated and not self.terminated
        for k, v in self.components.items():
            out[f"cost_components/{k}"] = np.asarray(v, dtype=np.float32)
        for k, v in self.infos.items():
            out[f"infos/{k}"] = np.asarray(v, dtype=np.float64)
        # Signals from the float64 observations (the stored float32 ones would move a
        # predicate's sign when it is within ~1e-8 of 0).
        for k, v in self.signals().items():
            out[f"signals/{k}"] = np.asarray(v, dtype=np.float64)
        return out


def run_episode(env, task: Task, policy, episode_index: Optional[int] = None, seed: Optional[int] = None):
    """One episode of ``policy`` (``reset(obs, info)``, ``act(obs, info)``) on ``env``."""
    options = None if episode_index is None else {"episode_index": int(episode_index)}
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(obs, info)
    rec = EpisodeRecorder(task, obs)
    while not rec.done:
        action = policy.act(obs, info)
        obs, reward, terminated, truncated, info = env.step(action)
        rec.step(action, obs, reward, terminated, truncated, info)
    return rec


# ---------------------------------------------------------------------------- workers


def _scalars(info: dict) -> Dict[str, float]:
    return {k: float(v) for k, v in info.items() if isinstance(v, (int, float, bool, np.floating, np.integer))}


class Worker:
    """The environments of one task in one process: by slot (lock-step episodes) and
    by seed (whole-episode jobs, ``env(seed)``)."""

    def __init__(self, task_name: str, reset_noise: float = 0.0):
        self.task = get_task(task_name)
        self.reset_noise = reset_noise  # for the slot envs (evaluation), see make_env
        self.slots: Dict[int, object] = {}
        self._by_seed: Dict[int, object] = {}
        self.cache: Dict[object, object] = {}  # for jobs: e.g. loaded behaviour policies

    def env(self, seed: int):
        if seed not in self._by_seed:
            from .envs import make_env

            for old in self._by_seed.values():
                old.close()
            self._by_seed = {seed: make_env(self.task.name, seed)}
        return self._by_seed[seed]

    def reset(self, requests):
        out = []
        for slot, seed, episode in requests:
            if slot not in self.slots:
                from .envs import make_env

                self.slots[slot] = make_env(self.task.name, seed, reset_noise=self.reset_noise)
            obs, _ = self.slots[slot].reset(seed=seed, options={"episode_index": episode})
            out.append(obs)
        return out

    def step(self, actions):
        out = []
        for slot, action in actions:
            obs, r, term, trunc, info = self.slots[slot].step(action)
            out.append((obs, float(r), bool(term), bool(trunc), _scalars(info)))
        return out

    def close(self):
        for env in [*self.slots.values(), *self._by_seed.values()]:
            env.close()


def _serve(conn, task_name: str, reset_noise: float) -> None:
    worker = Worker(task_name, reset_noise)
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                break
            if cmd == "call":
                fn, job = arg
                try:
                    conn.send(("ok", fn(worker, job)))
                except Exception as err:  # noqa: BLE001 - re-raised in the parent
                    conn.send(("error", err))
            else:
                conn.send(getattr(worker, cmd)(arg))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        worker.close()
        conn.close()


class EnvPool:
    """``workers`` processes holding environments of one task (0: this process).

    ``slots`` envs are spread round-robin over the workers for ``reset``/``step``.
    ``start``: the multiprocessing start method (``spawn``: safe beside torch threads;
    ``fork``: fast, for collection)."""

    def __init__(self, task_name: str, workers: int, slots: int = 0, start: str = "spawn", reset_noise: float = 0.0):
        self.task_name = task_name
        self.workers = max(0, int(workers))
        if slots:
            self.workers = max(1, min(self.workers, slots))
        self.local = Worker(task_name, reset_noise) if self.workers == 0 else None
        self.conns, self.procs = [], []
        self._pending: Deque = deque()  # calls sent and not yet received (see _send)
        ctx = mp.get_context(start if start in mp.get_all_start_methods() else "spawn")
        for _ in range(self.workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child, task_name, reset_noise), daemon=True)
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)

    def _owner(self, slot: int) -> int:
        return slot % max(self.workers, 1)

    def _send(self, cmd: str, items: Dict[int, tuple]) -> None:
        """Hand `cmd` for these slots to their workers; `_receive` collects the replies.
        Calls are answered in the order they were sent (each worker's pipe is FIFO)."""
        per: List[list] = [[] for _ in range(max(self.workers, 1))]
        for slot, payload in items.items():
            per[self._owner(slot)].append((slot, *payload))
        if self.local is not None:
            self._pending.append(dict(zip((b[0] for b in per[0]), getattr(self.local, cmd)(per[0]))))
            return
        for w, batch in enumerate(per):
            if batch:
                self.conns[w].send((cmd, batch))
        self._pending.append([(w, [b[0] for b in batch]) for w, batch in enumerate(per) if batch])

    def _receive(self) -> Dict[int, object]:
        """The replies of the oldest call of `_send` not yet received."""
        sent = self._pending.popleft()
        if self.local is not None:
            return sent
        out = {}
        for w, slots in sent:
            out.update(zip(slots, self.conns[w].recv()))
        return out

    def _scatter(self, cmd: str, items: Dict[int, tuple]) -> Dict[int, object]:
        assert not self._pending, "a step_async is still waiting for step_wait"
        self._send(cmd, items)
        return self._receive()

    def reset(self, requests: Dict[int, Tuple[int, int]]) -> Dict[int, np.ndarray]:
        """slot -> (seed, episode index): the reset observations."""
        return self._scatter("reset", requests)

    def step(self, actions: Dict[int, np.ndarray]) -> Dict[int, tuple]:
        """slot -> action: (obs, reward, terminated, truncated, scalar infos)."""
        return self._scatter("step", {s: (a,) for s, a in actions.items()})

    def step_async(self, actions: Dict[int, np.ndarray]) -> None:
        """Start `step(actions)` and return at once, so that the caller can work (e.g.
        choose the actions of other slots) while the workers step; `step_wait` returns
        the results of the oldest step_async not yet waited for."""
        self._send("step", {s: (a,) for s, a in actions.items()})

    def step_wait(self) -> Dict[int, tuple]:
        return self._receive()

    def map(self, fn: Callable, jobs: Iterable) -> Iterator[Tuple[int, object]]:
        """(job index, fn(worker, job)) in the order the jobs finish; ``fn`` must be a
        module-level function.  Each worker runs one job at a time."""
        jobs = list(jobs)
        if self.local is not None:
            for i, job in enumerate(jobs):
                yield i, fn(self.local, job)
            return
        todo, busy = list(enumerate(jobs))[::-1], {}
        for conn in self.conns:
            if todo:
                i, job = todo.pop()
                conn.send(("call", (fn, job)))
                busy[conn] = i
        while busy:
            for conn in wait(list(busy)):
                status, value = conn.recv()
                i = busy.pop(conn)
                if status == "error":
                    raise value
                if todo:
                    j, job = todo.pop()
                    conn.send(("call", (fn, job)))
                    busy[conn] = j
                yield i, value

    def close(self) -> None:
        if self.local is not None:
            self.local.close()
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

