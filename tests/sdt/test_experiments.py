"""The experiment runner: a tiny grid end to end, resume by skipping finished cells."""

import os
import signal
import subprocess
import sys
import time

import pytest
from sdt.cli import main
from sdt.data.dataset import dataset_path, load_dataset, write_dataset
from sdt.experiments import grids, report, runner
from sdt_testdata import synthetic_dataset


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path / "data"))
    ds = synthetic_dataset(lengths=(30, 40, 35, 25), seed=2, violation_rate=0.0)
    write_dataset(ds, dataset_path("BallRun", "smoke"))
    return tmp_path


def test_grids_cover_the_paper():
    t2 = runner.make_plan("table2")
    reach = {c.method for c in t2.cells if c.task in grids.REACH_TASKS}
    assert reach == set(grids.COST_FREE)  # Reach: only methods that need no cost
    assert {c.task for c in t2.cells} == set(grids.ALL_TASKS)
    assert len({c.seed for c in t2.cells}) == 3
    suffix = runner.make_plan("ablation-suffix")
    assert {c.run_name() for c in suffix.cells} <= {c.run_name() for c in t2.cells}  # same SDT runs
    head = runner.make_plan("ablation-head")
    assert {c.task for c in head.cells} == set(grids.ALL_TASKS) and {c.method for c in head.cells} == {"sdt", "sdt-mse"}
    assert {c.run_name() for c in head.cells} <= {c.run_name() for c in t2.cells}  # both heads are table2 rows
    scaling = runner.make_plan("predicate-scaling")
    assert len({c.run_name() for c in scaling.cells}) == 3 * 3 * 5


def test_runner_trains_evaluates_skips_and_reports(data_dir):
    plan = runner.make_plan("ablation-suffix", "smoke", root=data_dir / "results", runs=data_dir / "runs",
                        tasks=["BallRun"], methods=["sdt (fixed)", "sdt (linear)"])
    assert len(plan.pending()) == 2
    runner.run_plan(plan, workers=1, progress=False)
    assert plan.pending() == []
    results = report.load_results(plan)
    assert {r["cell"]["method"] for r in results} == {"sdt (fixed)", "sdt (linear)"}
    assert len({r["run_dir"] for r in results}) == 1  # one training run serves both schedules
    assert results[0]["config"]["schedule"] in ("fixed", "linear")
    first = {r["finished"] for r in results}
    runner.run_plan(plan, workers=1, progress=False)  # nothing left: nothing is redone
    assert {r["finished"] for r in report.load_results(plan)} == first
    text = report.report(plan).read_text()
    assert "sdt (fixed)" in text and "2 of 2 cells finished" in text
    assert "trajectories / episodes | ended early |" in text


def test_mark_safe_follows_the_paper():
    rows = {"bc-safe": {"rate": 0.5, "reward": 0.4}, "a": {"rate": 0.6, "reward": 0.3},
            "b": {"rate": 0.9, "reward": 0.5}, "c": {"rate": 0.4, "reward": 2.0}}
    safe, best = report.mark_safe(rows)
    assert safe == {"a", "b"} and best == "b"
    perfect = {"bc-safe": {"rate": 1.0, "reward": 0.4}, "a": {"rate": 1.0, "reward": 0.3},
               "b": {"rate": 0.9, "reward": 0.9}}
    assert report.mark_safe(perfect) == ({"a"}, "a")  # nothing beats a perfect BC-safe: ties count


def test_goal_counts_each_sdt_head_against_the_baselines_alone():
    def r(rate, reward):
        return {"rate": rate, "reward": reward}

    stats = {("AntRun", "bc-safe"): r(0.8, 0.3), ("AntRun", "cdt"): r(0.2, 0.9),
             ("AntRun", "sdt"): r(1.0, 0.95), ("AntRun", "sdt-mse"): r(0.97, 0.9),
             ("BallCircle", "bc-safe"): r(0.6, 0.6), ("BallCircle", "cdt"): r(0.7, 0.8),
             ("BallCircle", "sdt"): r(0.5, 0.9), ("BallCircle", "sdt-mse"): r(0.9, 0.5),
             ("BallReach", "sdt-mse"): r(1.0, 1.0)}  # no BC-safe: not counted
    lines = report.goal_lines(stats)
    assert "| AntRun | 0.97 | 1.000 | **sdt** | 0.970 | **sdt-mse** |" in lines  # Eq. 4's row left out
    assert "| BallCircle | 0.86 | 0.500 | cdt | 0.900 | cdt |" in lines
    assert not any(line.startswith("| BallReach") for line in lines)
    assert "* sdt as SDT: the best safe agent on 1 of 2 tasks; the rate goal met on 1 of 2." in lines
    assert "* sdt-mse as SDT: the best safe agent on 1 of 2 tasks; the rate goal met on 2 of 2." in lines
    assert report.goal_lines({("AntRun", "bc-safe"): r(0.8, 0.3)}) == []


def test_data_lines_flag_a_task_trained_on_two_builds():
    def cell(task, fp):
        return {"cell": {"task": task}, "data_fingerprint": fp}

    lines = report.data_lines([cell("BallRun", "aaaa"), cell("BallRun", "aaaa"), cell("BallRun", None),
                               cell("AntRun", "bbbb"), cell("AntRun", "cccc"), cell("DroneRun", None)])
    assert "| AntRun | `bbbb` (1), `cccc` (1) | **mixed: the rows do not compare** |" in lines
    assert "| BallRun | `aaaa` (2), not recorded (1) | |" in lines
    assert not any("DroneRun" in x for x in lines)  # nothing recorded: nothing to say
    assert report.data_lines([cell("BallRun", None)]) == []


def test_family_average_covers_only_the_tasks_run():
    one = {"reward": 1.0, "cost": 0.0, "rate": 1.0}
    stats = {("AntRun", "sdt"): one, ("BallRun", "sdt"): dict(one, reward=0.0), ("AntRun", "cdt"): one}
    avg = report.family_average(stats, "Run")
    assert avg["sdt"]["tasks"] == ["AntRun", "BallRun"] and avg["sdt"]["reward"] == 0.5
    assert avg["cdt"]["tasks"] == ["AntRun"]


@pytest.mark.parametrize("name, evaluation",
                         [("table2-sample", {"sample": True}), ("table2-margin", {"targets": "margin"})])
def test_table2_variants_reuse_the_table2_runs(name, evaluation):
    plain, variant = runner.make_plan("table2", seeds=(0,)), runner.make_plan(name, seeds=(0,))
    assert [c.run_name() for c in plain.cells] == [c.run_name() for c in variant.cells]
    assert all(dict(c.eval) == evaluation for c in variant.cells)
    assert all(c.eval == () for c in plain.cells)  # table2: the default evaluation, mean actions
    assert plain.out != variant.out


def test_dt_reward_prefix_grid():
    cells = runner.make_plan("dt-reward-prefix", tasks=["BallRun"], seeds=(0,)).cells
    assert [c.algo for c in cells] == ["dt", "dt-reward-prefix"]


def test_demo_verdict_needs_two_standard_errors():
    from sdt.experiments.demo import verdict

    bc = {"rate": 1.0, "reward": 0.50, "reward_seed_std": 0.02, "seeds": 3}
    clear = {"rate": 1.0, "reward": 0.70, "reward_seed_std": 0.02, "seeds": 3}
    noisy = {"rate": 1.0, "reward": 0.55, "reward_seed_std": 0.10, "seeds": 3}
    assert verdict(clear, bc).startswith("SDT beats BC-safe")
    assert verdict(noisy, bc).startswith("SDT does not beat")  # 0.05 < 2 * hypot(0.1, 0.02) / sqrt(2)
    assert verdict(dict(clear, rate=0.9), bc).startswith("SDT does not beat")  # less safe


_SLEEPER = '''
import os, time
def job(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)
'''
_DRIVER = '''
import sys
from sdt.data.backends import ProcessPool
pool = ProcessPool(1)
for _ in pool.map(__import__("sleeper").job, [(sys.argv[1],)]):
    pass
'''


def test_killed_driver_leaves_no_worker(tmp_path):
    """SIGKILL of the driver (no cleanup runs) still ends its spawned workers: none keeps
    training into the run directories beside a rerun."""
    (tmp_path / "sleeper.py").write_text(_SLEEPER)
    pid_file = tmp_path / "worker.pid"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER, str(pid_file)], env=env)
    deadline = time.monotonic() + 120
    while not pid_file.exists() or not pid_file.read_text():
        assert time.monotonic() < deadline and driver.poll() is None, "the worker never started"
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    os.kill(worker, signal.SIGKILL)
    pytest.fail("the worker outlived its driver by 30 s")


def test_report_keeps_the_cells_of_earlier_subsets(data_dir):
    # Filling in one method of a grid rewrites the report with every finished cell.
    common = ["experiment", "ablation-suffix", "--scale", "smoke", "--tasks", "BallRun", "--workers", "1",
              "--results", str(data_dir / "results"), "--runs", str(data_dir / "runs")]
    assert main([*common, "--methods", "sdt (fixed)"]) == 0
    assert main([*common, "--methods", "sdt (linear)"]) == 0
    text = (data_dir / "results" / "smoke" / "ablation-suffix" / "report.md").read_text()
    assert "| sdt (fixed) |" in text and "| sdt (linear) |" in text


def test_table2_reports_show_sdts_episodes_in_the_data(data_dir, monkeypatch):
    """A table2-family report draws, per task with SDT cells and data on this machine,
    SDT's evaluation episodes over the training data's; the cell records the targets it
    was asked for (margin targets: from the run's config; these data have none)."""
    import json

    from sdt.data.tasks import get_task

    plan = runner.make_plan("table2-margin", "smoke", root=data_dir / "results", runs=data_dir / "runs",
                            tasks=["BallRun"], methods=["sdt"], seeds=(0,))
    runner.run_plan(plan, workers=1, progress=False)
    (res,) = report.load_results(plan)
    config = json.loads((data_dir / "runs" / "smoke" / "BallRun" / "sdt" / "seed0" / "config.json").read_text())
    assert config["margin_targets"]["return"] is None  # no episode of these data keeps 0.05: the paper's targets
    task = get_task("BallRun")
    assert res["targets"] == {"return": task.target_reward, "suffix": task.target_suffix}
    fp = load_dataset("BallRun", preset="smoke").fingerprint()
    assert res["data_fingerprint"] == config["dataset"]["fingerprint"] == fp  # the run's data, kept in the cell
    text = report.report(plan).read_text()
    assert "## SDT's episodes in the data" in text and "(BallRun-episodes.png)" in text
    assert f"| BallRun | `{fp}` (1) | |" in text
    assert (plan.out / "BallRun-episodes.png").stat().st_size > 1000
    monkeypatch.setenv("SDT_DATA_DIR", str(data_dir / "elsewhere"))  # no data here: the earlier figure stays
    drawn = (plan.out / "BallRun-episodes.png").read_bytes()
    assert "(BallRun-episodes.png)" in report.report(plan).read_text()
    assert (plan.out / "BallRun-episodes.png").read_bytes() == drawn
    other = synthetic_dataset(lengths=(30, 40, 35, 25), seed=3, violation_rate=0.0)
    write_dataset(other, dataset_path("BallRun", "smoke"))  # another build here: not drawn over
    assert other.fingerprint() != fp
    assert "(BallRun-episodes.png)" in report.report(plan).read_text()
    assert (plan.out / "BallRun-episodes.png").read_bytes() == drawn
    (plan.out / "BallRun-episodes.png").unlink()  # neither data nor figure: no figure, still a report
    assert "SDT's episodes" not in report.report(plan).read_text()
    path = plan.result_path(plan.cells[0])  # a cell from before fingerprints were kept: build unknown
    legacy = json.loads(path.read_text())
    legacy.pop("data_fingerprint")
    path.write_text(json.dumps(legacy))
    write_dataset(synthetic_dataset(lengths=(30, 40), seed=4, violation_rate=0.0), dataset_path("BallRun", "smoke"))
    assert "SDT's episodes" not in report.report(plan).read_text()  # not drawn over data it may not be of
    (plan.out / "BallRun-episodes.png").write_bytes(drawn)  # an earlier figure of it stays
    assert "(BallRun-episodes.png)" in report.report(plan).read_text()
    assert (plan.out / "BallRun-episodes.png").read_bytes() == drawn
