"""The installed `stlrob` command, run as a subprocess."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import stlrob

PHI_RUN = "G(x < 1 & (!(v < 2) -> F[1,5] v < 2))"
# The command installed with this interpreter (a venv's bin/ need not be on PATH).
_HERE = Path(sys.executable).with_name("stlrob")
EXE = str(_HERE) if _HERE.is_file() else shutil.which("stlrob")
pytestmark = pytest.mark.skipif(EXE is None, reason="the stlrob command is not installed")


def run(*args, stdin=None):
    return subprocess.run([EXE, *args], input=stdin, capture_output=True, text=True, timeout=60)


@pytest.fixture
def traj():
    t = np.arange(30)
    return {"x": 0.9 * np.sin(t / 5.0), "v": 1.5 + 0.8 * np.sin(t / 2.0)}


def expected(traj, **kw):
    return stlrob.compile(PHI_RUN, **kw).robustness(traj)


def write_csv(path, traj):
    rows = "\n".join(f"{float(a)!r},{float(b)!r}" for a, b in zip(traj["x"], traj["v"]))
    path.write_text("x,v\n" + rows + "\n")
    return path


def test_eval_csv_npz_npy_and_stdin_agree(tmp_path, traj):
    want = expected(traj)
    csv = write_csv(tmp_path / "t.csv", traj)
    np.savez(tmp_path / "t.npz", **traj)
    np.save(tmp_path / "plain.npy", np.stack([traj["x"], traj["v"]], axis=1))
    structured = np.zeros(30, dtype=[("x", "f8"), ("v", "f8")])
    structured["x"], structured["v"] = traj["x"], traj["v"]
    np.save(tmp_path / "s.npy", structured)
    outputs = [
        run("eval", PHI_RUN, str(csv), "--format", "json"),
        run("eval", PHI_RUN, str(tmp_path / "t.npz"), "--format", "json"),
        run("eval", PHI_RUN, str(tmp_path / "plain.npy"), "--signals", "x,v", "--format", "json"),
        run("eval", PHI_RUN, str(tmp_path / "s.npy"), "--format", "json"),
        run("eval", PHI_RUN, "-", "--format", "json", stdin=csv.read_text()),
    ]
    for out in outputs:
        assert out.returncode == 0, out.stderr
        doc = json.loads(out.stdout)
        assert doc["robustness"] == pytest.approx(want, abs=0, rel=1e-15)
        assert doc["satisfied"] == (want > 0)


def test_series_text_json_and_npy(tmp_path, traj):
    csv = write_csv(tmp_path / "t.csv", traj)
    m = stlrob.compile(PHI_RUN)
    out = run("eval", PHI_RUN, str(csv), "--prefix", "--format", "json")
    np.testing.assert_allclose(json.loads(out.stdout)["prefix"], m.prefix(traj), rtol=0, atol=0)
    text = run("eval", PHI_RUN, str(csv), "--suffix")
    values = [float(v) for v in text.stdout.split("suffix:")[1].split()]
    np.testing.assert_allclose(values, m.suffix(traj), rtol=1e-9)
    target = tmp_path / "sig.npy"
    assert run("eval", PHI_RUN, str(csv), "--signal", "--output", str(target)).returncode == 0
    np.testing.assert_array_equal(np.load(target, allow_pickle=False), m.signal(traj))


def test_options_change_the_result(tmp_path, traj):
    csv = write_csv(tmp_path / "t.csv", traj)
    f = "F[1,5](v > 2.5)"
    for args, kw in [((), {}), (("--boundary", "pad"), {"boundary": "pad"}), (("--rho-max", "7"), {"rho_max": 7.0})]:
        doc = json.loads(run("eval", f, str(csv), "--format", "json", *args).stdout)
        got = doc["robustness"]
        want = stlrob.compile(f, **kw).robustness(traj)
        assert (got == "-inf" and want == -np.inf) or got == pytest.approx(want)


def test_smooth_semantics(tmp_path, traj):
    csv = write_csv(tmp_path / "t.csv", traj)
    smooth = stlrob.compile(PHI_RUN, semantics="smooth", temperature=10.0)
    doc = json.loads(run("eval", PHI_RUN, str(csv), "--semantics", "smooth", "--temperature", "10", "--signal",
                         "--format", "json").stdout)
    assert doc["robustness"] == smooth.robustness(traj) != expected(traj)
    np.testing.assert_array_equal(doc["signal"], smooth.signal(traj))
    doc = json.loads(run("eval", PHI_RUN, str(csv), "--semantics", "classical", "--format", "json").stdout)
    assert doc["robustness"] == expected(traj)


@pytest.mark.parametrize("options", [
    {"semantics": "smooth"},
    {"temperature": 10.0},
    {"semantics": "classical", "temperature": 1.0},
    *({"semantics": "smooth", "temperature": bad} for bad in (0.0, -1.0, float("inf"), float("nan"))),
    {"semantics": "smooth", "temperature": 1.0, "until": "strict"},
])
def test_bad_semantics_options_are_compiles_errors(tmp_path, traj, options):
    # Exactly the combinations stlrob.compile refuses, with its message.
    with pytest.raises(ValueError) as err:
        stlrob.compile(PHI_RUN, **options)
    args = [a for key, value in options.items() for a in (f"--{key}", str(value))]
    out = run("eval", PHI_RUN, str(write_csv(tmp_path / "t.csv", traj)), *args)
    assert (out.returncode, out.stdout, out.stderr) == (2, "", f"stlrob: error: {err.value}\n")


def test_check_exit_status(tmp_path, traj):
    csv = write_csv(tmp_path / "t.csv", traj)
    assert run("eval", "G(x < 2)", str(csv), "--check").returncode == 0
    assert run("eval", "G(x < 0.5)", str(csv), "--check").returncode == 1
    assert run("eval", "G(x < 0.5)", str(csv)).returncode == 0  # without --check


def test_parse_prints_canonical_form_and_signals(tmp_path):
    out = run("parse", "G(x<1 & (!(v<2) -> F[1,5] v<2))")
    assert out.returncode == 0
    lines = out.stdout.splitlines()
    assert stlrob.parse(lines[0]) == stlrob.parse(PHI_RUN)
    assert lines[1] == "signals: x, v"
    spec = tmp_path / "phi.stl"
    spec.write_text("# the paper's phi_run\n" + PHI_RUN + "\n")
    assert run("parse", f"@{spec}").stdout.splitlines()[0] == lines[0]


@pytest.mark.parametrize("args, message", [
    (("eval", "G(x < 1", "{csv}"), "line 1, column 8"),
    (("eval", "G(y < 1)", "{csv}"), "missing signals ['y']"),
    (("eval", "G(x < 1)", "missing.csv"), "no such file"),
    (("eval", "G(x < 1)", "{bad}"), "not a numeric CSV"),
    (("eval", "G(x < 1)", "{empty}"), "empty trajectory"),
    (("eval", "G(x < 1)", "{nan}"), "NaN in signal 'x' at index 1"),
    (("eval", "G(x < 1)", "{plain}"), "needs --signals"),
    (("eval", "G(x < 1)", "{csv}", "--output", "{tmp}/o.npy"), "--output needs one of"),
    (("eval", "G(x < 1)", "{csv}", "--semantics", "smooth"), "semantics='smooth' needs temperature=beta"),
    (("parse", "x == 1"), "'==' is not an STL operator"),
    (("parse", "@nowhere.stl"), "cannot read spec file"),
])
def test_user_errors_exit_2_with_one_clear_line(tmp_path, traj, args, message):
    files = {
        "csv": write_csv(tmp_path / "t.csv", traj),
        "bad": tmp_path / "bad.csv", "empty": tmp_path / "empty.csv", "nan": tmp_path / "nan.csv",
        "plain": tmp_path / "plain.npy", "tmp": tmp_path,
    }
    files["bad"].write_text("x,v\n1,2\n3,abc\n")
    files["empty"].write_text("x,v\n")
    files["nan"].write_text("x\n1\nnan\n2\n")
    np.save(files["plain"], np.zeros((3, 2)))
    out = run(*[a.format(**files) for a in args])
    assert out.returncode == 2
    assert out.stderr.startswith("stlrob: error: ")
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert out.stdout == ""


def test_pickled_npy_is_refused(tmp_path):
    path = tmp_path / "obj.npy"
    np.save(path, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    out = run("eval", "G(x < 1)", str(path), "--signals", "x")
    assert out.returncode == 2 and "Traceback" not in out.stderr


def test_module_entry_point(tmp_path, traj):
    csv = write_csv(tmp_path / "t.csv", traj)
    out = subprocess.run([sys.executable, "-m", "stlrob.cli", "eval", PHI_RUN, str(csv)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("robustness: ")
