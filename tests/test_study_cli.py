"""The study from the command line: the paper's outcome table in short trials, Ctrl-C
and ``reproduce --resume DIR``; ``run`` with ``--texture`` and ``--faults`` together."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import pytest
from skimage import data as skdata

from continuum_servo.cli import main

# 8 s trials: the corrected ones converge within 4 s and then hold 3 s (docs/results.md).
_GRID = ["--env", "no-bend", "--env", "one-bend", "--env", "two-bend"]
_GRID += ["--alpha", "1", "--alpha", "0.95", "--alpha", "0.75", "--seconds", "8"]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "continuum_servo.cli", *args]


def _finished(out) -> list[dict]:
    records = [json.loads(p.read_text()) for p in (out / "trials").glob("*.json")]
    return [r for r in records if not r.get("interrupted")]


def test_paper_outcomes_in_short_trials_after_ctrl_c_and_resume(tmp_path, capsys):
    out = tmp_path / "study"
    # Its own session, so that SIGINT reaches the whole group, workers included, as a
    # terminal's Ctrl-C does.
    proc = subprocess.Popen(
        _cli("reproduce", *_GRID, "--jobs", "2", "--no-progress", "--out", str(out)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not ((out / "trials").is_dir() and _finished(out)):
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 130, err
    assert f"continuum-servo reproduce --resume {out}" in err
    assert 1 <= len(_finished(out)) < 9  # some trials done, some not: that is what --resume is for
    # The resume through the same entry point in-process: only Ctrl-C needs a process,
    # and the trials it runs in this process need no pool of spawned workers either
    # (which trials a resume reruns does not depend on --jobs; test_study.py resumes a
    # parallel run too).
    with pytest.raises(SystemExit) as done:
        main(["reproduce", "--resume", str(out), "--jobs", "1", "--no-progress", "--no-figures"])
    assert done.value.code == 0, capsys.readouterr().err
    assert not list(out.glob("*.png"))  # nor did the interrupted run draw any
    trials = json.loads((out / "summary.json").read_text())["trials"]
    outcome = {(t["env"], t["alpha"]): t["outcome"] for t in trials}
    assert len(outcome) == 9 and not any(t.get("interrupted") for t in trials)
    # The paper's table: no correction orbits in one bend and fails in two; the
    # corrected loop converges everywhere.
    assert outcome[("one-bend", 1.0)] == "orbiting"
    assert outcome[("two-bend", 1.0)] in ("diverged", "orbiting", "stalled")
    for env in ("no-bend", "one-bend", "two-bend"):
        for alpha in (0.95, 0.75):
            assert outcome[(env, alpha)] == "converged", (env, alpha)


def test_run_with_texture_and_faults_end_to_end(tmp_path, capsys):
    texture = tmp_path / "brick.png"
    assert cv2.imwrite(str(texture), skdata.brick())
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as info:
        main(
            ["run", "--env", "no-bend", "--seconds", "6", "--texture", str(texture),
             "--faults", "drop=0.1,blank=0.02", "--out", str(out), "--no-progress",
             "--no-figures"]
        )  # fmt: skip
    assert info.value.code == 0, capsys.readouterr().err
    (record,) = json.loads((out / "summary.json").read_text())["trials"]
    with (out / record["csv"]).open() as fh:
        rows = list(csv.DictReader(fh))
    faults = [r["faults"] for r in rows]
    assert faults.count("drop") >= 0.05 * len(rows) and "blank" in faults
    # Dropped and blank frames to the end: the trial still counts as converged.
    assert record["outcome"] == "converged" and record["final_distance_px"] < 10.0
