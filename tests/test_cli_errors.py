"""evaluate.py as a user meets it: one-line errors with exit 2, ``--debug`` tracebacks, and
``compare`` under Ctrl-C (keeps finished runs, marked partial) and SIGKILL (no orphans)."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def evaluate(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "evaluate.py", *argv],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def bad_scenario(tmp_path) -> Path:
    f = tmp_path / "cell.toml"
    f.write_text(
        "[[loops]]\nn_state = 4\nlog2_det_a = 2.0\n\n[[loops]]\nn_state = 4\nlog2_det_a = 2.0\n"
        "rho = 2.0\n"
    )
    return f


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (("compare", "--scenario", "{bad}"), ("cell.toml", "loops[1]", "rho")),
        (("compare", "--set", "distance_ul_m=1e160"), ("loops[0]", "distance_ul_m")),
        (("compare", "--scenario", "{missing}"), ("nope.toml", "does not exist")),
        (("compare", "--agents", "{missing}"), ("nope.toml", "model.zip")),
        (("compare", "--sweep", "bogus_field=1,2"), ("bogus_field",)),
        (("compare", "--seeds"), ("--seeds", "expected at least one argument")),
        (("compare", "--steps", "-5"), ("steps must be >= 1",)),
        (("compare", "--seeds", "-2"), ("seeds",)),
        (("paper", "--out", "{out}", "--fig2-points", "1"), ("fig2_points",)),
        (("bound", "--out", "{out}", "--cycles", "0"), ("cycles",)),
        (("bound", "--out", "{out}", "--quick", "--cycles", "50"), ("--quick", "--cycles")),
        (("nosuch",), ("unknown subcommand",)),
    ],
)
def test_errors_are_one_line_and_exit_2(argv, needles, bad_scenario, tmp_path):
    subs = {"{bad}": str(bad_scenario), "{missing}": str(tmp_path / "nope.toml")}
    subs["{out}"] = str(tmp_path / "out")
    res = evaluate(*(subs.get(a, a) for a in argv), "--out", str(tmp_path / "o"))
    assert res.returncode == 2, res.stderr
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in res.stderr
    line = err[-1]
    assert line.startswith("evaluate.py"), err
    if argv[0] != "nosuch":
        assert len(err) == 1, err  # nothing but the error line
    for needle in needles:
        assert needle in line, (needle, line)
    assert not (tmp_path / "o").exists()  # a failed run leaves no output folder


def test_warnings_are_one_line(tmp_path):
    f = tmp_path / "cell.toml"
    f.write_text("horizon = 3\n[[loops]]\nrho = 0.02\n")
    res = evaluate(
        "compare",
        "--scenario",
        str(f),
        "--schemes",
        "EqualShare",
        "--seeds",
        "0",
        "--no-plots",
        "--no-progress",
        "--out",
        str(tmp_path / "o"),
    )
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "ScenarioWarning" in ln]
    assert lines and all("loops[0] gives no n_state" in ln for ln in lines), res.stderr
    assert "warnings.warn" not in res.stderr and "scenario.py" not in res.stderr


def test_debug_shows_the_traceback(bad_scenario, tmp_path):
    res = evaluate("compare", "--scenario", str(bad_scenario), "--debug", "--out", str(tmp_path))
    assert res.returncode != 0 and "Traceback" in res.stderr and "loops[1]" in res.stderr


# --------------------------------------------------------------------------------------
# Interruptions
# --------------------------------------------------------------------------------------
def _start_compare(out: Path, n_seeds: int = 30) -> tuple[subprocess.Popen, list[str]]:
    cmd = [
        sys.executable,
        "evaluate.py",
        "compare",
        "--scenario",
        "default",
        "--n-seeds",
        str(n_seeds),
        "--schemes",
        "JointOptimal",
        "EqualShare",
        # Runs long enough (200 cycles, ~60 runs) that the signal, sent once 2 have
        # finished, always lands while most are still to come, even on a loaded machine.
        "--steps",
        "200",
        "--workers",
        "2",
        "--no-plots",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=ENV,
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=True,  # its own process group: the test's Ctrl-C goes to it only
        # A terminal's foreground job: SIGINT not ignored, even when this test runs from a
        # background job of a non-interactive shell (which would hand the ignore down).
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    log: list[str] = []

    def pump() -> None:
        assert proc.stderr is not None
        for chunk in iter(lambda: proc.stderr.read1(256), b""):
            log.append(chunk.decode(errors="replace"))

    threading.Thread(target=pump, daemon=True).start()
    return proc, log


def _wait_for_finished_runs(proc: subprocess.Popen, log: list[str], n: int = 2) -> None:
    """Until the progress bar shows ``n`` finished runs (or fail after a generous wait)."""
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        done = [int(m) for m in re.findall(r"(\d+)/\d+ \[", "".join(log))]
        if done and max(done) >= n:
            return
        assert proc.poll() is None, "".join(log)
        time.sleep(0.2)
    proc.kill()
    pytest.fail("compare finished no run in time:\n" + "".join(log))


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_keeps_the_finished_runs_as_a_partial_report(tmp_path):
    out = tmp_path / "cmp"
    proc, log = _start_compare(out)
    _wait_for_finished_runs(proc, log)
    workers = _children(proc.pid)
    assert workers
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the whole process group gets it
    rc = proc.wait(timeout=60)
    text = "".join(log)
    assert rc == 130, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert "marked partial" in text
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    data = json.loads((out / "results.json").read_text())
    assert data["partial"] is True and 2 <= len(rows) < 60
    assert data["config"]["runs_finished"] == len(rows) and data["config"]["runs_planned"] == 60
    assert "PARTIAL: interrupted after" in (out / "summary.md").read_text()
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigkill_of_compare_leaves_no_workers(tmp_path):
    out = tmp_path / "cmp"
    proc, log = _start_compare(out)
    _wait_for_finished_runs(proc, log, n=1)
    workers = _children(proc.pid)
    assert len(workers) >= 2, workers
    proc.kill()  # SIGKILL of compare alone: no handler runs
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers), [p for p in workers if _alive(p)]
    assert not out.exists()  # killed before the report phase: nothing half-written
