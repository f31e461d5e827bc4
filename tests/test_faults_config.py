"""Fault configuration: the ``[faults]`` table of environment files and ``--faults`` specs.

Every bad value is one InputError line naming the input (file or option) and the field.
"""

import pytest

from continuum_servo.cli import _user_message
from continuum_servo.errors import InputError
from continuum_servo.sim import (
    Environment,
    FaultConfig,
    FaultSchedule,
    RobotConfig,
    SlackTendon,
    environment_with_faults,
    faults_from_spec,
    load_environment,
)


def test_defaults_are_all_off():
    cfg = FaultConfig()
    assert not cfg.enabled
    assert cfg.spec() == "none"
    assert Environment().faults == cfg
    assert load_environment("one-bend").faults == cfg


def test_inline_spec_of_the_issue():
    cfg = faults_from_spec("drop=0.05,freeze=0.02,blank=10-11,occlude=20-25,slack=2@30")
    assert cfg.drop == FaultSchedule(rate=0.05)
    assert cfg.freeze == FaultSchedule(rate=0.02)
    assert cfg.blank == FaultSchedule(periods_s=((10.0, 11.0),))
    assert cfg.occlude == FaultSchedule(periods_s=((20.0, 25.0),))
    assert cfg.slack == (SlackTendon(tendon=2, at_s=30.0),)
    assert cfg.enabled
    # untouched kinds stay off
    assert not cfg.saturate.enabled and cfg.delay_frames == 0 and cfg.jitter_s == 0.0


def test_schedule_terms_combine_a_rate_and_periods():
    cfg = faults_from_spec("drop=0.01+2-3+5.5-6, slack=0@1+3@2.5, delay_frames=2, jitter_s=0.004")
    assert cfg.drop.rate == 0.01
    assert cfg.drop.periods_s == ((2.0, 3.0), (5.5, 6.0))
    assert [(s.tendon, s.at_s) for s in cfg.slack] == [(0, 1.0), (3, 2.5)]
    assert cfg.delay_frames == 2 and cfg.jitter_s == 0.004


def test_schedule_in_period_is_half_open():
    sched = FaultSchedule(periods_s=((1.0, 2.0),))
    assert not sched.in_period(0.999)
    assert sched.in_period(1.0) and sched.in_period(1.999)
    assert not sched.in_period(2.0)


@pytest.mark.parametrize(
    "spec",
    [
        "none",
        "drop=0.05",
        "blur=0.1+3-4,blur_px=20",
        "reorder=0.2,reorder_frames=3,jitter_s=0.01",
        "slack=1@0.5,delay_frames=4,saturate=7-8",
    ],
)
def test_spec_round_trips(spec):
    cfg = faults_from_spec(spec)
    assert faults_from_spec(cfg.spec()) == cfg


def test_spec_overrides_the_base_key_by_key():
    base = faults_from_spec("drop=0.1,blank=1-2")
    cfg = faults_from_spec("drop=0.2,occlude=3-4", base)
    assert cfg.drop.rate == 0.2
    assert cfg.blank == base.blank  # kept from the base
    assert cfg.occlude.periods_s == ((3.0, 4.0),)
    assert faults_from_spec("none", base) == FaultConfig()


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ("drop=1.5", "drop.rate"),
        ("dorp=0.1", "dorp"),
        ("blank=11-10", "blank.periods_s"),
        ("blank=abc", "blank"),
        ("blank=0.1+0.2", "blank"),
        ("slack=2x30", "slack.0"),
        ("slack=99@1", "slack.0.tendon"),
        ("delay_frames=1.5", "delay_frames"),
        ("delay_frames=-1", "delay_frames"),
        ("jitter_s=nan", "jitter_s"),
        ("drop=0.1,drop=0.2", "drop"),
    ],
)
def test_bad_inline_values_name_the_field_and_key(spec, field):
    with pytest.raises(InputError) as err:
        faults_from_spec(spec)
    msg = str(err.value)
    assert msg.startswith(f"faults: field '{field}'")
    assert "\n" not in msg


@pytest.mark.parametrize("spec", ["", "   ", "drop", "=0.1", "drop="])
def test_malformed_inline_spec(spec):
    with pytest.raises(InputError, match=r"^faults: "):
        faults_from_spec(spec)


def test_spec_from_a_toml_file(tmp_path):
    path = tmp_path / "burst.toml"
    path.write_text(
        'drop = 0.1\nblank = [[1.0, 2.0]]\nslack = ["1@3"]\n[occlude]\nperiods_s = [[4, 5]]\n'
    )
    cfg = faults_from_spec(str(path))
    assert cfg.drop.rate == 0.1
    assert cfg.blank.periods_s == ((1.0, 2.0),)
    assert cfg.occlude.periods_s == ((4.0, 5.0),)
    assert cfg.slack == (SlackTendon(tendon=1, at_s=3.0),)
    # a [faults] table (as in an environment file) works too
    table = tmp_path / "table.toml"
    table.write_text("[faults]\nfreeze = 0.3\n")
    assert faults_from_spec(str(table)).freeze.rate == 0.3


def test_bad_toml_file_names_the_file_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("drop = 0.1\nfrezze = 0.2\n")
    with pytest.raises(InputError) as err:
        faults_from_spec(str(path))
    # the library names the field faults, the CLI its option (cli._user_message)
    assert str(err.value) == f"faults {path}: field 'frezze': unknown key"
    assert _user_message(err.value) == f"--faults {path}: field 'frezze': unknown key"
    with pytest.raises(InputError, match=r"^faults: .*missing.toml: file not found$"):
        faults_from_spec(str(tmp_path / "missing.toml"))
    broken = tmp_path / "broken.toml"
    broken.write_text("drop = \n")
    with pytest.raises(InputError, match=r"^faults: .*broken.toml: invalid TOML"):
        faults_from_spec(str(broken))


def _env_file(tmp_path, faults_table: str):
    path = tmp_path / "env.toml"
    path.write_text(f'name = "faulty"\n[robot]\nn_tendons = 4\n[faults]\n{faults_table}\n')
    return path


def test_environment_file_faults_table(tmp_path):
    env = load_environment(_env_file(tmp_path, 'drop = 0.05\nblank = "10-11"\nslack = ["3@2"]'))
    assert env.faults.drop.rate == 0.05
    assert env.faults.blank.periods_s == ((10.0, 11.0),)
    assert env.faults.slack == (SlackTendon(tendon=3, at_s=2.0),)


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ("dropp = 0.1", "faults.dropp"),
        ("drop = -0.1", "faults.drop.rate"),
        ("drop = true", "faults.drop"),
        ('freeze = "x"', "faults.freeze"),
        ("blur_px = 0.5", "faults.blur_px"),
        ('slack = ["4@1"]', "faults"),  # the robot has tendons 0 to 3
        ("[faults.blank]\nratee = 0.1", "faults.blank.ratee"),
    ],
)
def test_environment_file_fault_errors_name_file_and_field(tmp_path, table, field):
    path = _env_file(tmp_path, table)
    with pytest.raises(InputError) as err:
        load_environment(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: field '{field}'"), msg
    assert "\n" not in msg


def test_cli_faults_on_an_environment_are_checked_against_its_robot():
    three = Environment(robot=RobotConfig(n_tendons=3))
    ok = environment_with_faults(three, faults_from_spec("slack=2@1,drop=0.1", three.faults))
    assert ok.faults.drop.rate == 0.1 and ok.faults.slack[0].tendon == 2
    with pytest.raises(InputError) as err:
        environment_with_faults(three, faults_from_spec("slack=3@1"))
    assert str(err.value) == (
        "faults: field 'slack': tendon 3 does not exist (the robot has 3 tendons, 0 to 2)"
    )
