"""``--faults`` at the command line: bad values exit 2 with one line; faults reach the logs."""

import csv

import pytest

from continuum_servo.cli import main


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


@pytest.mark.parametrize(
    ("faults", "needle"),
    [
        ("dorp=0.1", "--faults: field 'dorp': unknown key"),
        ("drop=2", "--faults: field 'drop.rate'"),
        ("blank=3-1", "--faults: field 'blank.periods_s'"),
        ("slack=99@1", "--faults: field 'slack.0.tendon'"),
        ("drop", "--faults: expected key=value"),
        ("missing.toml", "missing.toml: file not found"),
    ],
)
@pytest.mark.parametrize("command", ["run", "reproduce"])
def test_bad_faults_exit_2_with_one_line(tmp_path, capsys, command, faults, needle):
    argv = [command, "--faults", faults, "--out", str(tmp_path / "o")]
    if command == "run":
        argv[1:1] = ["--env", "no-bend"]
    code, _, err = _cli(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]
    assert "Traceback" not in err


def test_env_faults_and_cli_faults_reach_the_trial_log(tmp_path, capsys):
    env = tmp_path / "faulty.toml"
    env.write_text('name = "faulty"\n[faults]\nblank = "0.5-0.7"\n')
    out = tmp_path / "r"
    argv = ["run", "--env", str(env), "--faults", "drop=1-1.2", "--seconds", "1.5"]
    argv += ["--seed", "2", "--no-progress", "--no-figures"]
    code, _, _ = _cli([*argv, "--out", str(out)], capsys)
    assert code == 0
    (csv_path,) = (out / "trials").glob("*.csv")
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 45  # every period has its row, frame or not
    by_time = {round(float(r["t_s"]), 3): r for r in rows}
    for t, row in by_time.items():
        if 0.5 <= t < 0.7:  # from the environment file
            assert row["reason"] == "blank_frame" and row["faults"] == "blank"
        elif 1.0 <= t < 1.2:  # from --faults, on top of the file's
            assert row["reason"] in ("no_frame", "watchdog") and row["faults"] == "drop"
            assert row["held"] == "1" and row["target_x_px"] == ""
        else:
            assert row["faults"] == ""
