"""Hostile input to the `sdt` command: every user error is one line on stderr and exit 2."""

import json
import pickle

import h5py
import numpy as np
import pytest
import torch
from sdt.cli import main
from sdt.data.dataset import dataset_path, write_dataset
from sdt_testdata import synthetic_dataset


@pytest.fixture
def data(tmp_path, monkeypatch):
    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path / "data"))
    write_dataset(synthetic_dataset(lengths=(30, 40, 35), seed=2, violation_rate=0.0), dataset_path("BallRun", "smoke"))
    return tmp_path


def _one_line_error(capsys, *argv):
    rc = main(list(argv))
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"sdt {argv[0]}: ")
    return err


def _crafted(tmp_path, change) -> str:
    path = tmp_path / "crafted.hdf5"
    write_dataset(synthetic_dataset(seed=3), path)
    with h5py.File(path, "r+") as f:
        change(f)
    return str(path)


def _manifest(f, **edit):
    m = json.loads(f.attrs["manifest"])
    m.update(edit)
    f.attrs["manifest"] = json.dumps(m)


CRAFTED = {
    "manifest is a list": lambda f: f.attrs.__setitem__("manifest", "[]"),
    "task is a number": lambda f: _manifest(f, task=123),
    "spec with a syntax error": lambda f: _manifest(f, spec="G(bndry > "),
    "unknown task": lambda f: _manifest(f, task="NoSuchTask"),
    "manifest not JSON": lambda f: f.attrs.__setitem__("manifest", "{"),
    "declares 2^40 rows": lambda f: (f.__delitem__("rewards"),
                                     f.create_dataset("rewards", shape=(2**40,), dtype="f4", chunks=(1024,))),
    "soft-link loop": lambda f: (f.__delitem__("observations"), f.__setitem__("observations", h5py.SoftLink("/loop")),
                                 f.__setitem__("loop", h5py.SoftLink("/observations"))),
    "group instead of array": lambda f: (f.__delitem__("actions"), f.create_group("actions")),
    "string array": lambda f: (f.__delitem__("costs"), f.create_dataset("costs", data=np.array([b"x"] * 24))),
}


@pytest.mark.parametrize("command", ["relabel", "data-report"])
@pytest.mark.parametrize("case", sorted(CRAFTED))
def test_crafted_datasets(tmp_path, data, capsys, command, case):
    path = _crafted(tmp_path, CRAFTED[case])
    _one_line_error(capsys, command, "BallRun", "--path", path, "--no-cache")


@pytest.mark.parametrize("content", [b"", b"\x00" * 7, np.random.default_rng(0).bytes(4096)])
def test_files_that_are_not_datasets(tmp_path, data, capsys, content):
    path = tmp_path / "junk.hdf5"
    path.write_bytes(content)
    _one_line_error(capsys, "relabel", "BallRun", "--path", str(path))


def test_missing_dataset_and_preset(data, capsys):
    assert "sdt collect" in _one_line_error(capsys, "train", "BallRun", "--data-preset", "nope", "--scale", "smoke")
    _one_line_error(capsys, "train", "BallRun", "--data-preset", "../etc", "--scale", "smoke")
    _one_line_error(capsys, "relabel", "BallRun", "--preset", "nope")
    _one_line_error(capsys, "collect", "BallRun", "--preset", "nope")
    _one_line_error(capsys, "train", "BallRun", "--dataset", str(data / "missing.hdf5"), "--scale", "smoke")
    _one_line_error(capsys, "train", "NoSuchTask", "--scale", "smoke")


def _train(data, *extra):
    return main(["train", "BallRun", "--data-preset", "smoke", "--scale", "smoke", "--steps", "2", "--quiet",
                 "--run-dir", str(data / "run"), *extra])


def test_run_dir_that_holds_a_run(data, capsys):
    assert _train(data) == 0
    capsys.readouterr()
    assert "already holds a run" in _one_line_error(capsys, "train", "BallRun", "--data-preset", "smoke", "--scale",
                                                     "smoke", "--run-dir", str(data / "run"))
    _one_line_error(capsys, "train", "BallRun", "--data-preset", "smoke", "--scale", "smoke", "--resume",
                    "--run-dir", str(data / "other"))


def test_bc_safe_without_satisfying_episodes(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path))
    write_dataset(synthetic_dataset(lengths=(30, 40), seed=2, violation_rate=1.0), dataset_path("BallRun", "unsafe"))
    err = _one_line_error(capsys, "train", "BallRun", "--algo", "bc-safe", "--data-preset", "unsafe",
                          "--scale", "smoke", "--run-dir", str(tmp_path / "run"))
    assert "no episodes to train on" in err


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _bad_checkpoints(tmp_path):
    marker = tmp_path / "pwned"
    files = {"empty.pt": b"", "random.pt": np.random.default_rng(1).bytes(2048),
             "pickle.pt": pickle.dumps(_Payload(str(marker)))}
    for name, content in files.items():
        (tmp_path / name).write_bytes(content)
    torch.save({"model": {}, "meta": _Payload(str(marker))}, tmp_path / "malicious.pt")
    torch.save({"model": {"w": torch.zeros(2)}}, tmp_path / "no-meta.pt")
    torch.save({"model": {"w": torch.zeros(2)}, "meta": "{}"}, tmp_path / "empty-meta.pt")
    torch.save({"model": {"w": torch.zeros(2)}, "meta": "not json"}, tmp_path / "bad-meta.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    return marker, sorted(set(files) | {"malicious.pt", "no-meta.pt", "empty-meta.pt", "bad-meta.pt", "list.pt"})


def test_eval_of_bad_checkpoints(tmp_path, data, capsys):
    marker, names = _bad_checkpoints(tmp_path)
    for name in names:
        _one_line_error(capsys, "eval", str(tmp_path / name), "--episodes", "1", "--seeds", "0", "--workers", "1")
    assert not marker.exists()  # nothing was unpickled
    _one_line_error(capsys, "eval", str(tmp_path / "nonexistent"), "--workers", "1")
    _one_line_error(capsys, "align", str(tmp_path / "random.pt"), "--workers", "1")


def test_resume_from_a_bad_checkpoint(tmp_path, data, capsys):
    marker, _ = _bad_checkpoints(tmp_path)
    run = data / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((tmp_path / "malicious.pt").read_bytes())
    _one_line_error(capsys, "train", "BallRun", "--data-preset", "smoke", "--scale", "smoke", "--resume",
                    "--run-dir", str(run))
    assert not marker.exists()


def test_a_bad_spec_on_the_command_line(data, capsys):
    _one_line_error(capsys, "relabel", "BallRun", "--preset", "smoke", "--spec", "G(x >")
    _one_line_error(capsys, "relabel", "BallRun", "--preset", "smoke", "--spec", "G(nosignal > 0)")
