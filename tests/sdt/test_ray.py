"""Grids and collection on Ray (docs/cluster.md): the same cells with the same numbers and
the same data as without Ray; a killed worker or driver loses no finished cell.

One local Ray of 2 CPUs on the loopback interface serves the module (started the way
`sdt experiment --ray` starts one); skipped when Ray is not installed (pip install ".[ray]").
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

# What sdt.data.backends.init_ray sets for a local Ray, before Ray is imported: loopback only.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
ray = pytest.importorskip("ray")

from sdt.data import backends  # noqa: E402
from sdt.data.dataset import _arrays, dataset_path, load_dataset, write_dataset  # noqa: E402
from sdt.experiments import report, runner  # noqa: E402
from sdt_testdata import synthetic_dataset  # noqa: E402

GRID = dict(name="table2", scale="smoke", tasks=["BallRun"], methods=["sdt", "cdt", "bc-safe"])
METHODS = ",".join(GRID["methods"])


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A local Ray (2 CPUs, loopback) and a data directory holding a synthetic smoke dataset."""
    old = os.environ.get("SDT_DATA_DIR")
    data = tmp_path_factory.mktemp("data")
    os.environ["SDT_DATA_DIR"] = str(data)
    write_dataset(synthetic_dataset(lengths=(30, 40, 35, 25), seed=2, violation_rate=0.0),
                  dataset_path("BallRun", "smoke"))
    if ray.is_initialized():
        ray.shutdown()
    backends.init_ray(None, num_cpus=2)
    address = ray.get_runtime_context().gcs_address
    yield address
    ray.shutdown()
    if old is None:
        os.environ.pop("SDT_DATA_DIR", None)
    else:
        os.environ["SDT_DATA_DIR"] = old


def _plan(root: Path):
    return runner.make_plan(GRID["name"], GRID["scale"], root=root / "results", runs=root / "runs",
                            tasks=GRID["tasks"], methods=GRID["methods"])


def _numbers(plan) -> dict:
    """cell -> what it measured: the summary (less the timing share) and every episode's
    return, cost and robustness."""
    out = {}
    for r in report.load_results(plan):
        summary = {k: v for k, v in r["summary"].items() if k != "monitor_share"}
        episodes = [(e["return"], e["cost"], e["robustness"]) for e in r["episodes"]]
        out[(r["cell"]["task"], r["cell"]["method"], r["cell"]["seed"])] = (summary, episodes)
    return out


@pytest.fixture(scope="module")
def reference(cluster, tmp_path_factory):
    """The grid run without Ray (local worker processes)."""
    plan = _plan(tmp_path_factory.mktemp("local"))
    runner.run_plan(plan, workers=1, progress=False)
    numbers = _numbers(plan)
    assert len(numbers) == len(plan.cells) == 3
    return numbers


def test_local_ray_is_on_loopback(cluster):
    assert cluster.startswith("127.0.0.1:")
    assert ray.cluster_resources()["CPU"] == 2


def test_grid_on_ray_matches_local(cluster, reference, tmp_path, capsys):
    plan = _plan(tmp_path)
    runner.run_plan(plan, ray="", progress=True)
    assert plan.pending() == []
    assert _numbers(plan) == reference
    out = capsys.readouterr().out
    assert "3 training runs on a local Ray (2 CPUs; each task num_cpus=1, num_gpus=0)" in out
    assert [line.split("]")[0] for line in out.splitlines() if line.startswith("[")] == ["[1/3", "[2/3", "[3/3"]
    rec = json.loads(plan.result_path(plan.cells[0]).read_text())
    assert rec["run_dir"] == str(plan.runs / plan.cells[0].run_name())  # as without Ray, not the workers' path
    first = {p: p.read_bytes() for p in map(plan.result_path, plan.cells)}
    runner.run_plan(plan, ray="", progress=False)  # nothing pending: nothing redone
    assert {p: p.read_bytes() for p in first} == first


def _ray_workers(name: str):
    """Pids of the worker processes running task ``name`` (Ray names them ray::NAME)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(f"ray::{name}".encode()):
                pids.append(int(proc.name))
        except OSError:
            pass
    return pids


def test_killed_worker_loses_no_cell(cluster, reference, tmp_path):
    """A worker killed mid-grid (SIGKILL): Ray runs its task again, every other cell is kept."""
    plan = _plan(tmp_path)
    killed, stop = [], threading.Event()

    def killer():
        while not stop.is_set() and not killed:
            pids = _ray_workers("_run_group")
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.02)

    thread = threading.Thread(target=killer)
    thread.start()
    try:
        runner.run_plan(plan, ray="", progress=False)
    finally:
        stop.set()
        thread.join()
    assert killed, "no worker was seen running a training run"
    assert plan.pending() == []
    assert _numbers(plan) == reference


def _sdt_experiment(tmp_path: Path, address: str) -> subprocess.Popen:
    cmd = [sys.executable, "-c", "import sys; from sdt.cli import main; sys.exit(main())", "experiment", "table2",
           "--scale", "smoke", "--tasks", "BallRun", "--methods", METHODS, "--results", str(tmp_path / "results"),
           "--runs", str(tmp_path / "runs"), "--ray", address]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def test_killed_driver_resumes(cluster, reference, tmp_path):
    """`sdt experiment --ray ADDRESS`, its driver killed (SIGKILL) after the first finished
    cell: the rerun keeps the finished cells as they are and runs only the others."""
    plan = _plan(tmp_path)
    proc = _sdt_experiment(tmp_path, cluster)
    try:
        deadline = time.monotonic() + 600  # a bound for a loaded machine (CI under load took > 90 s)
        while not any(p.is_file() for p in map(plan.result_path, plan.cells)):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no cell finished"
            time.sleep(0.02)
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    kept = {p: p.read_bytes() for p in map(plan.result_path, plan.cells) if p.is_file()}
    assert 1 <= len(kept) < len(plan.cells), "the driver was killed mid-grid"
    rerun = _sdt_experiment(tmp_path, cluster)
    try:  # a bound for a loaded machine, as above; on a timeout the pipes are still closed
        out, err = rerun.communicate(timeout=600)
    finally:
        if rerun.poll() is None:
            rerun.kill()
            rerun.communicate()
    assert rerun.returncode == 0, err
    assert f"3 cells, {len(kept)} done, {3 - len(kept)} to run" in out
    assert {p: p.read_bytes() for p in kept} == kept  # finished cells are not redone
    assert _numbers(plan) == reference


def test_collect_on_ray_gives_the_same_data(cluster, tmp_path):
    """A tiny collection with every family (PPO policies shipped with the package, passed
    through the object store) and thinning: the same file, byte for byte, with or
    without Ray."""
    pytest.importorskip("bullet_safety_gym")
    from sdt.data.collect import Preset, collect

    spec = Preset("tiny-ray", episodes=6, keep=5, chunk=2, thin_bins=4, knobs_fraction=0.4, ppo_fraction=0.4,
                  burst_fraction=0.5)
    local = collect("BallRun", spec, seed=3, workers=1, root=tmp_path / "a", progress=False)
    on_ray = collect("BallRun", spec, seed=3, workers=2, root=tmp_path / "b", progress=False, ray="")
    a, b = load_dataset(path=local.path), load_dataset(path=on_ray.path)
    assert {f["family"] for f in a.manifest["behaviors"]} >= {"knobs", "ppo"}
    assert a.manifest["family_counts"]["ppo"] > 0
    xa, xb = _arrays(a), _arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype and xa[k].shape == xb[k].shape and xa[k].tobytes() == xb[k].tobytes(), k
    assert a.manifest["checksums"] == b.manifest["checksums"] and a.manifest == b.manifest
    assert local.path.read_bytes() == on_ray.path.read_bytes()  # the dataset file, byte for byte
    assert on_ray.manifest["throughput"]["runs"][0]["backend"] == "ray"  # timings: the sidecar JSON only


def test_failed_run_is_reported_after_the_others(cluster, tmp_path):
    """A job that raises (a negative learning rate): the other cell is written, then one
    error names the failed run."""
    plan = _plan(tmp_path)
    good, bad = plan.cells[0], replace(plan.cells[2], train=(("lr", -1.0),))
    plan.cells = [good, bad]
    with pytest.raises(RuntimeError, match=rf"^1 of 2 training runs failed .* first {bad.run_name()}: "
                                           r"ValueError: .*learning rate"):
        runner.run_plan(plan, ray="", progress=False)
    assert plan.pending() == [bad]


def test_ray_missing_is_a_user_error(tmp_path):
    """Without Ray installed, --ray is one line and exit status 2; `import sdt` needs no Ray."""
    code = ("import sys; sys.modules['ray'] = None; import sdt, sdt.cli, sdt.experiments.runner, sdt.data.collect; "
            "from sdt.cli import main; sys.exit(main(sys.argv[1:]))")
    env = dict(os.environ, SDT_DATA_DIR=str(tmp_path))
    r = subprocess.run([sys.executable, "-c", code, "experiment", "table2", "--scale", "smoke", "--tasks", "BallRun",
                        "--methods", "sdt", "--results", str(tmp_path / "r"), "--runs", str(tmp_path / "x"), "--ray"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == ['sdt experiment: --ray needs Ray, which is not installed: '
                                             'pip install "stlrob[ray]" (from a checkout: pip install ".[ray]")']


def test_ray_flag_takes_an_optional_address():
    from sdt.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["collect", "BallRun"]).ray is None  # no Ray
    assert parse(["collect", "BallRun", "--ray"]).ray == ""  # a local Ray
    assert parse(["experiment", "table2", "--ray", "10.0.0.1:6379"]).ray == "10.0.0.1:6379"
    assert parse(["experiment", "table2", "--ray=auto", "--device", "cuda"]).device == "cuda"
