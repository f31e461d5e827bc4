"""The study runner and the `run` / `reproduce` commands: files, fields, interruption, resume."""

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

import continuum_servo.experiments.study as study_module
from continuum_servo.cli import main
from continuum_servo.experiments.plots import import_matplotlib
from continuum_servo.experiments.study import StudyConfig, TrialSpec, run_study, trial_specs

SUMMARY_FIELDS = {
    "env",
    "alpha",
    "estimator",
    "seed",
    "seconds",
    "converged",
    "time_to_converge_s",
    "outcome",
    "final_distance_px",
    "theta_hat_final_deg",
    "true_correction_deg",
    "theta_hat_std_last_10s_deg",
}
CSV_COLUMNS = [
    "t_s",
    "target_x_px",
    "target_y_px",
    "distance_px",
    "theta_hat_deg",
    "theta_meas_deg",
    "flow_x_px",
    "flow_y_px",
    "cmd_x_px",
    "cmd_y_px",
    "q0_mm",
    "q1_mm",
    "q2_mm",
    "q3_mm",
    "true_roll_deg",
]


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


def test_paper_grid_is_three_envs_by_four_alphas_plus_extras():
    specs = trial_specs(StudyConfig())
    assert len(specs) == 12
    assert {(s.env, s.alpha) for s in specs} == {
        (e, a) for e in ("no-bend", "one-bend", "two-bend") for a in (1.0, 0.95, 0.75, 0.5)
    }
    assert all(s.seconds == 70.0 and s.estimator == "iir" for s in specs)
    more = trial_specs(StudyConfig(estimators=("kalman", "broyden"), seeds=2))
    assert len(more) == 3 * 2 * (4 + 2)
    assert len({s.trial_id for s in more}) == len(more)


def test_run_writes_summary_csv_and_figures(tmp_path, capsys):
    out = tmp_path / "r"
    code, stdout, _ = _cli(
        [
            "run",
            "--env",
            "no-bend",
            "--alpha",
            "0.9",
            "--seconds",
            "6",
            "--out",
            str(out),
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0
    assert "1 trial(s)" in stdout and "180 frames" in stdout
    summary = json.loads((out / "summary.json").read_text())
    (rec,) = summary["trials"]
    assert SUMMARY_FIELDS <= set(rec)
    assert rec["env"] == "no-bend" and rec["alpha"] == 0.9 and rec["estimator"] == "iir"
    assert rec["seconds"] == pytest.approx(6.0)
    # The correction learnt in no-bend (-60 deg roll) is on the right side of zero.
    assert rec["true_correction_deg"] == pytest.approx(-60.0, abs=1.0)
    assert rec["theta_hat_final_deg"] < -30.0
    rows = list(csv.reader((out / rec["csv"]).open()))
    assert rows[0][: len(CSV_COLUMNS)] == CSV_COLUMNS
    assert len(rows) == 1 + 180
    text = (out / rec["csv"]).read_text().lower()
    assert "nan" not in text and "inf" not in text
    for name in ("fig_distance.png", "fig_theta_hat.png", "fig_target_path.png", "summary.md"):
        assert (out / name).stat().st_size > 0
    assert "no-bend" in (out / "summary.md").read_text()


def test_reproduce_in_parallel_then_resume_skips_done_trials(tmp_path, capsys, monkeypatch):
    imports: list[str] = []  # the figures' imports: started once, when the last trial runs alone

    def counted() -> None:
        imports.append(threading.current_thread().name)
        import_matplotlib()

    monkeypatch.setattr(study_module, "import_matplotlib", counted)
    out = tmp_path / "s"
    code, _, _ = _cli(
        [
            "reproduce",
            "--env",
            "no-bend",
            "--alpha",
            "1",
            "--alpha",
            "0.95",
            "--seconds",
            "2",
            "--jobs",
            "2",
            "--out",
            str(out),
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0
    assert imports == ["prefetch"]
    recs = json.loads((out / "summary.json").read_text())["trials"]
    assert sorted(r["alpha"] for r in recs) == [0.95, 1.0]
    assert all(not r["interrupted"] for r in recs)
    # A missing record is rerun on --resume, the complete one is not.
    (out / "trials" / "no-bend_iir_a1_s0.json").unlink()
    stamp = (out / "trials" / "no-bend_iir_a0.95_s0.csv").stat().st_mtime_ns
    figure = (out / "fig_distance.png").stat().st_mtime_ns
    result = run_study(StudyConfig(), out, resume=True, jobs=1, show_progress=False, figures=False)
    assert result.figures == [] and (out / "fig_distance.png").stat().st_mtime_ns == figure
    assert result.ran == ["no-bend_iir_a1_s0"]
    assert result.skipped == ["no-bend_iir_a0.95_s0"]
    assert (out / "trials" / "no-bend_iir_a0.95_s0.csv").stat().st_mtime_ns == stamp
    assert len(json.loads((out / "summary.json").read_text())["trials"]) == 2


def test_sigterm_keeps_rows_and_marks_interrupted_then_resume_completes(tmp_path):
    out = tmp_path / "i"
    cmd = [
        sys.executable,
        "-m",
        "continuum_servo.cli",
        "run",
        "--env",
        "no-bend",
        "--seconds",
        "60",
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    csv_path = out / "trials" / "no-bend_iir_a0.95_s0.csv"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if csv_path.exists() and len(csv_path.read_text().splitlines()) > 30:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    rows = len(csv_path.read_text().splitlines()) - 1
    rec = json.loads((out / "summary.json").read_text())["trials"][0]
    assert rec["interrupted"] is True
    # "frames" counts the in-memory record's periods: the trial stopped at a period
    # boundary, so the record and the CSV hold the same periods.
    assert 30 <= rec["frames"] == rows < 1800
    # Resume reruns the interrupted trial, shortened here through the saved study.
    study = json.loads((out / "study.json").read_text())
    study["seconds"] = 2.0
    (out / "study.json").write_text(json.dumps(study))
    spec = TrialSpec(env="no-bend", alpha=0.95, seconds=2.0)
    kw = {"jobs": 1, "show_progress": False, "specs": [spec], "figures": False}
    result = run_study(StudyConfig(), out, resume=True, **kw)
    assert result.ran == [spec.trial_id]
    rec = json.loads((out / "summary.json").read_text())["trials"][0]
    assert rec["interrupted"] is False and rec["frames"] == 60


def test_shared_run_fields_are_declared_once_and_keep_the_files_key_order():
    from typing import get_args

    from continuum_servo.experiments import fields
    from continuum_servo.experiments.trial import TrialConfig
    from continuum_servo.tasks import DEFAULT_MOTION, TASKS

    assert fields.DEFAULT_MOTION_TEXT == DEFAULT_MOTION
    assert get_args(get_args(fields.Task)[0]) == TASKS
    models = (TrialConfig, TrialSpec, StudyConfig)
    for name in ("estimator_params", "task", "dwell_s", "motion", "target", "seconds"):
        infos = [m.model_fields[name] for m in models]
        assert len({repr((i.annotation, i.metadata)) for i in infos}) == 1, name
    assert [m().target for m in (TrialConfig, StudyConfig)] == ["marker", "marker"]
    for bad in ({"dwell_s": 0}, {"motion": "sine:x"}, {"target": "patch:"}, {"seconds": 4e3}):
        for model in models:
            with pytest.raises(ValueError, match=next(iter(bad))):
                model(**({"env": "no-bend"} if model is TrialSpec else {}), **bad)
    # The field order is the key order of study.json and of each trial's config.
    assert list(TrialSpec.model_fields) == [
        *("env", "estimator", "alpha", "estimator_params", "task", "dwell_s", "motion"),
        *("seed", "seconds", "texture", "faults", "plant", "target"),
    ]
    assert list(StudyConfig.model_fields) == [
        *("envs", "alphas", "estimators", "estimator_params", "task", "dwell_s", "motion"),
        *("seeds", "first_seed", "seconds", "texture", "faults", "plant", "target"),
    ]


def _signal_here(signum):
    """Send ``signum`` to this process (the handlers must be the main thread's)."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers need the main thread")
    os.kill(os.getpid(), signum)


def test_a_signal_inside_a_period_ends_the_trial_after_that_period():
    # A SIGTERM landing in the per-frame callback once raised there: the record then held
    # a period more than the rows the callback wrote. Now it ends the trial at the
    # period boundary. The signal comes before this callback writes its row.
    from continuum_servo.experiments.study import trial_config
    from continuum_servo.experiments.trial import Trial
    from continuum_servo.signals import stop_on_signals

    trial, rows = Trial(trial_config(TrialSpec(env="no-bend", seconds=1.0))), []

    def on_frame(step, truth):
        if len(rows) == 10:
            _signal_here(signal.SIGTERM)
        rows.append(step.t_s)

    with stop_on_signals() as stopped:
        record = trial.run(on_frame, stop=stopped)
    assert stopped() and rows == list(record.t_s) and len(rows) == 11
    assert len(trial.truths) == 11


def test_run_one_trial_interrupted_inside_a_period_keeps_record_and_csv_equal(tmp_path):
    # progress is called from inside the per-frame callback, after 30 periods.
    from continuum_servo.experiments.study import run_one_trial

    def progress(n):
        _signal_here(signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    spec = TrialSpec(env="no-bend", seconds=2.0)
    summary, record = run_one_trial(spec, tmp_path, progress=progress)
    with (tmp_path / "trials" / f"{spec.trial_id}.csv").open() as fh:
        t_csv = [float(row["t_s"]) for row in csv.DictReader(fh)]
    assert summary["interrupted"] is True
    assert summary["frames"] == len(record.t_s) == len(t_csv) == 30
    assert t_csv == pytest.approx(record.t_s, abs=1e-6)
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is given back


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "--env", "no-bend", "--alpha", "1.5"], "--alpha"),
        (["run", "--env", "no-such-env"], "no-such-env"),
        (["run", "--env", "no-bend", "--estimator", "magic"], "--estimator"),
        (["run", "--env", "no-bend", "--seconds", "-1"], "--seconds"),
        (["run", "--env", "no-bend", "--texture", "/nonexistent/tex.png"], "tex.png"),
        (["reproduce", "--resume", "/nonexistent/results"], "--resume"),
        (["reproduce", "--estimator", "magic"], "--estimator"),
        (["reproduce", "--seeds", "0"], "--seeds"),
    ],
)
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, argv, needle):
    code, _, err = _cli([*argv, "--out", str(tmp_path / "x")] if argv[0] == "run" else argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0]
    assert "Traceback" not in err


def test_env_file_error_names_file_and_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nroll_deg = "ninety"\n')
    code, _, err = _cli(["run", "--env", str(bad), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "bad.toml" in err and "roll_deg" in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "o" / "summary.json")


def test_run_records_for_replay_and_writes_video(tmp_path, capsys):
    import cv2

    from continuum_servo.recording import load_recording

    out, rec_dir, video = tmp_path / "r", tmp_path / "rec", tmp_path / "view.mp4"
    code, _, err = _cli(
        [
            "run",
            "--env",
            "one-bend",
            "--seconds",
            "2",
            "--out",
            str(out),
            "--record",
            str(rec_dir),
            "--video",
            str(video),
            "--no-progress",
            "--no-figures",
        ],
        capsys,
    )
    assert code == 0, err
    assert not list(out.glob("*.png")) and (out / "summary.md").is_file()
    recording = load_recording(rec_dir)
    assert len(recording) == 60
    # The recording's rows are the trial log's rows (same commands, same times).
    log = list(csv.DictReader((out / "trials" / "one-bend_iir_a0.95_s0.csv").open()))
    samples = list(csv.DictReader((rec_dir / "samples.csv").open()))
    assert [r["cmd_x_px"] for r in samples] == [r["cmd_x_px"] for r in log]
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 60
    code, _, err = _cli(
        ["replay", str(rec_dir), "--alpha", "0.9", "--out", str(tmp_path / "rep")], capsys
    )
    assert code == 0, err
    assert (tmp_path / "rep" / "replay.csv").is_file()


def test_fault_naming_a_missing_tendon_is_bad_input(tmp_path, capsys):
    code, _, err = _cli(
        ["run", "--env", "no-bend", "--faults", "slack=5@1", "--out", str(tmp_path / "o")], capsys
    )
    assert code == 2 and "--faults" in err and len(err.strip().splitlines()) == 1


def test_no_correction_trial_records_alpha_one(tmp_path, capsys):
    out = tmp_path / "n"
    code, _, err = _cli(
        [
            "run",
            "--env",
            "no-bend",
            "--estimator",
            "none",
            "--seconds",
            "2",
            "--out",
            str(out),
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0, err
    (rec,) = json.loads((out / "summary.json").read_text())["trials"]
    assert rec["estimator"] == "none" and rec["alpha"] == 1.0
    assert rec["theta_hat_final_deg"] == 0.0
    assert (out / "fig_target_path.png").is_file()
