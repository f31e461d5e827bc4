"""The sweep: designs, parameters, the table, the report, the CLI and its bad input."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from continuum_servo.cli import _user_message, main
from continuum_servo.errors import InputError
from continuum_servo.experiments.sweep import (
    ESTIMATOR_CHOICES,
    PARAMETERS,
    RESULT_COLUMNS,
    SweepDesign,
    design_fingerprint,
    design_from_file,
    environment_for,
    latin_hypercube,
    parse_param,
    sweep_points,
    sweep_trial_config,
    sweep_trials,
)
from continuum_servo.experiments.sweep_report import (
    estimator_label,
    format_region,
    region_of_convergence,
    roll_bins,
    wilson_interval,
)
from continuum_servo.sim import load_environment


def test_grids_are_half_open_for_angles_and_closed_otherwise():
    _, roll = parse_param("roll_deg=-180:180:15")
    assert roll.values == tuple(float(v) for v in range(-180, 180, 15))
    assert len(roll.values) == 24
    _, mu = parse_param("mu=0.1:0.4:0.1")
    assert mu.values == pytest.approx((0.1, 0.2, 0.3, 0.4))
    _, listed = parse_param("noise_std=1,4")
    assert listed.values == (1.0, 4.0)
    _, rng = parse_param("mu=0.1:0.4")
    assert rng.is_range and (rng.low, rng.high) == (0.1, 0.4)
    _, tex = parse_param("texture=generated,a.png")
    assert tex.values == ("generated", "a.png")


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("friction=0.1:0.2", "unknown parameter 'friction'"),
        ("mu=", "no values"),
        ("mu", "no values"),
        ("mu=0.4:0.1", "holds no values"),
        ("roll_deg=10:10:5", "holds no values"),
        ("mu=0.1:0.4:0", "step must be > 0"),
        ("mu=a:b", "not a number"),
        ("mu=1:2:3:4", "expected LO:HI"),
    ],
)
def test_bad_param_specs_name_the_option(text, fragment):
    with pytest.raises(InputError) as err:
        parse_param(text)
    assert err.value.field == "params" and fragment in str(err.value)
    # the library names the field params, the CLI its option (and the text given)
    assert _user_message(err.value) == "--param" + str(err.value).removeprefix("params")
    assert "\n" not in str(err.value)


def test_latin_hypercube_has_one_point_per_stratum_and_is_seeded():
    n, d = 17, 3
    pts = latin_hypercube(n, d, np.random.default_rng(5))
    assert pts.shape == (n, d)
    assert np.all((pts >= 0) & (pts < 1))
    for j in range(d):
        assert sorted(np.floor(pts[:, j] * n).astype(int)) == list(range(n))
    assert np.array_equal(pts, latin_hypercube(n, d, np.random.default_rng(5)))
    assert not np.array_equal(pts, latin_hypercube(n, d, np.random.default_rng(6)))


def test_design_crosses_grid_samples_estimators_and_seeds():
    design = SweepDesign(
        params={
            "roll_deg": parse_param("roll_deg=-90:90:90")[1],
            "mu": parse_param("mu=0.1:0.3")[1],
        },
        samples=4,
        estimators=("iir", "kalman"),
        alphas=(0.95, 0.5),
        seeds=2,
    )
    points = sweep_points(design)
    assert len(points) == 2 * 4
    assert sorted({p["roll_deg"] for p in points}) == [-90.0, 0.0]
    mus = sorted(p["mu"] for p in points if p["roll_deg"] == 0.0)
    assert [math.floor((m - 0.1) / 0.05) for m in mus] == [0, 1, 2, 3]  # one per stratum
    trials = sweep_trials(design)
    assert len(trials) == 8 * 3 * 2  # (iir 0.95, iir 0.5, kalman) x 2 seeds
    assert len({t.trial_id for t in trials}) == len(trials)
    assert sweep_trials(design) == trials  # stable
    assert set(ESTIMATOR_CHOICES) >= {"iir", "none", "kalman", "broyden"}


def test_parameters_reach_the_environment():
    point = {
        "roll_deg": -180.0,
        "roll_drift_deg_per_s": 0.25,
        "mu": 0.3,
        "backlash_mm": 0.05,
        "hysteresis_mm": 0.02,
        "anisotropy": -0.2,
        "hunting_mm": 0.004,
        "noise_std": 6.0,
        "jpeg_quality": 40,
    }
    env = environment_for("one-bend", point)
    for name, value in point.items():
        assert PARAMETERS[name].effective(env) == pytest.approx(value), name
    assert PARAMETERS["texture"].effective(env) == "generated"
    with pytest.raises(InputError, match=r"^params mu: field 'friction.mu'") as err:
        environment_for("one-bend", {"mu": 5.0})
    assert _user_message(err.value).startswith("--param mu: field 'friction.mu'")
    # valid parameters before and after the bad one: the bad one is named (the point is
    # validated once, and parameter by parameter only when that fails)
    bad = {"roll_deg": 30.0, "noise_std": 3.0, "jpeg_quality": 101, "mu": 0.2}
    with pytest.raises(InputError, match=r"^params jpeg_quality: field 'camera.jpeg_quality'"):
        environment_for("one-bend", bad)
    with pytest.raises(InputError, match=r"^params texture: ") as err:
        environment_for("one-bend", {"texture": "no-such-file.png"})
    assert _user_message(err.value).startswith("--param texture: texture '")


def test_wilson_interval_closed_form():
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    z2 = 1.959963984540054**2
    assert wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)))
    assert wilson_interval(20, 20) == pytest.approx((20 / (20 + z2), 1.0))
    assert wilson_interval(0, 0) == (0.0, 1.0)


def _rows(rates_by_bin):
    """20 trials per bin at the given success counts."""
    rows = []
    for b, k in rates_by_bin.items():
        for i in range(20):
            rows.append({"roll_deg": -180.0 + 15.0 * b + 7.5, "converged": i < k})
    return rows


def test_region_of_convergence_is_the_longest_run_of_good_measured_bins():
    # Bins 10..14 good (-30 to 45 deg), bin 15 bad, bins 16..17 good: longest is 10..14.
    counts = {b: 20 for b in range(10, 15)} | {15: 10, 16: 19, 17: 18}
    bins = roll_bins(_rows(counts))
    assert region_of_convergence(bins) == (-30.0, 45.0)
    # Across the cut at +-180 deg: bins 22, 23, 0, 1 good.
    bins = roll_bins(_rows({22: 20, 23: 19, 0: 20, 1: 18, 2: 17}))
    assert region_of_convergence(bins) == (150.0, 210.0)
    assert format_region((150.0, 210.0)) == "[150, 180) and [-180, -150) deg (60 deg wide)"
    assert format_region((-30.0, 45.0)) == "[-30, 45) deg"
    # A bin with too few trials does not count even at 100 %.
    few = [r for r in _rows({5: 20}) if r["converged"]][:19]
    assert region_of_convergence(roll_bins(few)) is None
    assert region_of_convergence(roll_bins(_rows(dict.fromkeys(range(24), 20)))) == (
        -180.0,
        180.0,
    )


def test_sweep_file_and_bad_file(tmp_path):
    good = tmp_path / "s.toml"
    good.write_text(
        'env = "no-bend"\nsamples = 3\nestimators = ["iir", "none"]\n'
        '[params]\nroll_deg = "-180:180:90"\nmu = "0.1:0.2"\nnoise_std = [1, 2]\n'
    )
    data = design_from_file(good)
    design = SweepDesign.model_validate(data)
    assert len(sweep_points(design)) == 4 * 2 * 3
    bad = tmp_path / "bad.toml"
    bad.write_text('[params]\nfriction = "0:1"\n')
    with pytest.raises(InputError, match=r"bad.toml: field 'params.friction': unknown"):
        design_from_file(bad)


def _sweep(tmp_path, *extra):
    args = ["sweep", "--env", "no-bend", "--param", "roll_deg=-60:60:60", "--seconds", "1.5"]
    args += ["--jobs", "1", "--no-progress", *extra]
    with pytest.raises(SystemExit) as exc:
        main(args)
    return exc.value.code


@pytest.fixture(scope="module")
def default_sweep(tmp_path_factory) -> Path:
    """The folder of :func:`_sweep`'s sweep with no other option, run once for the tests
    that read it (each copies it before changing it)."""
    out = tmp_path_factory.mktemp("default") / "sw"
    assert _sweep(None, "--out", str(out)) == 0
    return out


def test_sweep_cli_writes_the_table_and_resumes_without_rerunning(tmp_path, capsys, default_sweep):
    out = tmp_path / "sw"
    shutil.copytree(default_sweep, out)
    table = pq.read_table(out / "sweep.parquet").to_pylist()
    assert list(table[0]) == list(RESULT_COLUMNS)
    assert [r["roll_deg"] for r in table] == [-60.0, 0.0]
    assert all(r["estimator"] == "iir" and r["alpha"] == 0.95 for r in table)
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert csv_lines[0].split(",") == list(RESULT_COLUMNS) and len(csv_lines) == 3
    for name in ("summary.md", "fig_success_vs_roll.png"):
        assert (out / name).is_file()
    before = (out / "rows.jsonl").read_text()
    figure = (out / "fig_success_vs_roll.png").stat().st_mtime_ns
    (out / "summary.md").unlink()
    capsys.readouterr()
    # Resume with the same design: nothing runs, nothing changes; --no-figures writes the
    # summary again but leaves the figure as it was.
    assert _sweep(tmp_path, "--out", str(out), "--resume", "--no-figures") == 0
    stdout = capsys.readouterr().out
    assert "0 run now, 2 kept" in stdout and ".png" not in stdout
    assert (out / "rows.jsonl").read_text() == before
    assert (out / "summary.md").is_file()
    assert (out / "fig_success_vs_roll.png").stat().st_mtime_ns == figure
    # Another design, or the same folder without --resume: exit 2, one line, nothing lost.
    assert _sweep(tmp_path, "--out", str(out), "--resume", "--seconds", "2") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --resume:") and "another design" in err and "\n" not in err
    assert _sweep(tmp_path, "--out", str(out)) == 2
    assert capsys.readouterr().err.startswith("error: --out:")
    assert (out / "rows.jsonl").read_text() == before
    assert json.loads((out / "sweep.json").read_text())["trials"] == 2


@pytest.mark.parametrize(
    ("extra", "option"),
    [
        (["--param", "bogus=1:2"], "--param"),
        (["--param", "mu="], "--param mu="),
        (["--param", "mu=0.1:0.3"], "--samples"),
        (["--estimator", "magic"], "--estimator"),
        (["--alpha", "1.5"], "--alpha"),
        (["--task", "dance"], "--task"),
        (["--engine", "spark"], "--engine"),
        (["--address", "auto"], "--address"),
        (["--engine", "ray", "--address", "ray://127.0.0.1:1"], "--address"),
        (["--engine", "ray", "--address", "http://127.0.0.1:1"], "--address"),
    ],
)
def test_sweep_bad_input_exits_2_with_one_line(tmp_path, capsys, extra, option):
    out = tmp_path / "bad"
    assert _sweep(tmp_path, "--out", str(out), *extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {option}") and "\n" not in err
    assert not (out / "rows.jsonl").exists()


def test_sigterm_keeps_the_rows_and_resume_finishes_without_duplicates(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "term"
    args = [sys.executable, "-m", "continuum_servo.cli", "sweep", "--env", "no-bend"]
    args += ["--param", "roll_deg=-90:90:45", "--seconds", "1", "--jobs", "1", "--no-progress"]
    proc = subprocess.Popen([*args, "--out", str(out)], stderr=subprocess.PIPE, text=True)
    rows = out / "rows.jsonl"
    deadline = time.monotonic() + 240.0
    while proc.poll() is None and time.monotonic() < deadline:
        if rows.is_file() and rows.read_text().count("\n") >= 1:
            proc.send_signal(signal.SIGTERM)
            break
        time.sleep(0.05)
    _, err = proc.communicate(timeout=120.0)
    assert proc.returncode == 130, err
    assert "interrupted: rows so far kept" in err
    kept = [json.loads(line) for line in rows.read_text().splitlines()]
    assert 1 <= len(kept) < 4
    csv_rows = (out / "sweep.csv").read_text().splitlines()[1:]
    assert len(csv_rows) == len(kept)
    # The resume through the same entry point in-process: only the SIGTERM needs a process.
    with pytest.raises(SystemExit) as done:
        main([*args[3:], "--out", str(out), "--resume", "--no-figures"])
    assert done.value.code == 0
    ids = [json.loads(line)["trial_id"] for line in rows.read_text().splitlines()]
    assert sorted(ids) == [f"{i:06d}" for i in range(4)]
    assert rows.read_text().startswith("".join(json.dumps(r) + "\n" for r in kept))


def test_estimator_order_holds_whole_variants_each_balanced_over_the_grid():
    design = SweepDesign(
        params={
            "roll_deg": parse_param("roll_deg=-180:180:90")[1],
            "mu": parse_param("mu=0.1:0.3")[1],
        },
        samples=3,
        estimators=("iir", "kalman"),
        alphas=(0.95, 0.5),
        order="estimator",
    )
    trials = sweep_trials(design)
    point_major = sweep_trials(design.model_copy(update={"order": "point"}))
    key = lambda t: (t.estimator, t.alpha, json.dumps(t.point, sort_keys=True))  # noqa: E731
    assert sorted(map(key, trials)) == sorted(map(key, point_major))  # same trials
    # Variant by variant, in the design's order: 4 rolls x 3 samples each.
    variants = [(t.estimator, t.alpha) for t in trials]
    assert variants == [("iir", 0.95)] * 12 + [("iir", 0.5)] * 12 + [("kalman", 1.0)] * 12
    # Within a variant, sample by sample: every run of 4 trials covers the roll grid once.
    for start in range(0, len(trials), 4):
        block = trials[start : start + 4]
        assert [t.point["roll_deg"] for t in block] == [-180.0, -90.0, 0.0, 90.0]
        assert len({t.point["mu"] for t in block}) == 1


def test_plant_reaches_every_trial_and_its_environment():
    design = SweepDesign(
        params={"roll_deg": parse_param("roll_deg=0,90")[1]}, plant="physics", seconds=1.0
    )
    trials = sweep_trials(design)
    assert {t.plant for t in trials} == {"physics"}
    spec, cfg = sweep_trial_config(trials[1])
    assert spec.plant == "physics" and cfg.env.plant == "physics"
    assert PARAMETERS["roll_deg"].effective(cfg.env) == pytest.approx(90.0)
    assert (
        sweep_trial_config(sweep_trials(design.model_copy(update={"plant": None}))[0])[1].env.plant
        == load_environment("one-bend").plant
    )
    # A design's fingerprint names its plant: a physics sweep never resumes an effects one.
    effects = design.model_copy(update={"plant": "effects"})
    fingerprints = {design_fingerprint(sweep_trials(d)) for d in (design, effects)}
    assert len(fingerprints) == 2


def test_sweep_on_the_effects_plant_is_the_default_sweep(tmp_path, capsys, default_sweep):
    assert load_environment("no-bend").plant == "effects"
    plain, effects = default_sweep, tmp_path / "effects"
    assert _sweep(tmp_path, "--out", str(effects), "--plant", "effects", "--no-figures") == 0
    assert json.loads((effects / "sweep.json").read_text())["design"]["plant"] == "effects"
    drop = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    tables = [pq.read_table(d / "sweep.parquet").to_pylist() for d in (plain, effects)]
    assert drop(tables[0]) == drop(tables[1])
    assert _sweep(tmp_path, "--out", str(tmp_path / "bad"), "--plant", "rubber") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --plant") and "\n" not in err
    assert not (tmp_path / "bad" / "rows.jsonl").exists()


def test_new_estimators_run_in_a_sweep_selected_by_name_or_label(tmp_path, capsys):
    out = tmp_path / "new"
    extra = ["--estimator", "iir", "--alpha", "0.95", "--alpha", "0.5"]
    for name in ("vector", "affine", "auto"):
        extra += ["--estimator", name]
    # 2 rolls x (iir 0.95, iir 0.5, vector, affine, auto) = 10 trials; run 3 of them.
    args = ["--out", str(out), *extra, "--only-estimator", "iir_a0.5", "--only-estimator"]
    assert _sweep(tmp_path, *args, "auto", "--max-trials", "3", "--no-figures") == 0
    rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]
    assert sorted((r["estimator"], r["alpha"]) for r in rows) == [
        ("auto", None),
        ("iir", 0.5),
        ("iir", 0.5),
    ]
    capsys.readouterr()
    resume = ["--out", str(out), *extra, "--resume"]
    assert _sweep(tmp_path, *resume, "--only-estimator", "magic") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --only-estimator: 'magic'") and "\n" not in err
    assert _sweep(tmp_path, *resume, "--max-trials", "0") == 2
    assert capsys.readouterr().err.startswith("error: --max-trials")
    assert _sweep(tmp_path, *resume, "--no-figures") == 0
    table = pq.read_table(out / "sweep.parquet").to_pylist()
    assert len(table) == 10 and len({r["trial_id"] for r in table}) == 10
    labels = {"iir_a0.95", "iir_a0.5", "vector", "affine", "auto"}
    assert {estimator_label(r) for r in table} == labels
    assert all(r["alpha"] is None for r in table if r["estimator"] != "iir")
    summary = (out / "summary.md").read_text()
    for label in labels:
        assert f"| {label} | 2 |" in summary, label


def test_uncrossed_grid_points_each_get_their_own_hypercube_points():
    design = SweepDesign(
        params={
            "roll_deg": parse_param("roll_deg=-180:180:90")[1],
            "mu": parse_param("mu=0.1:0.3")[1],
            "noise_std": parse_param("noise_std=0:8")[1],
        },
        samples=3,
        cross=False,
        order="estimator",
    )
    points = sweep_points(design)
    assert len(points) == 4 * 3  # not crossed: samples x grid points
    assert sorted(p["roll_deg"] for p in points) == sorted([-180.0, -90.0, 0.0, 90.0] * 3)
    for name, (lo, hi) in (("mu", (0.1, 0.3)), ("noise_std", (0.0, 8.0))):
        strata = sorted(math.floor((p[name] - lo) / (hi - lo) * 12) for p in points)
        assert strata == list(range(12)), name  # one hypercube of 12 points
    # Sample-major: each run of 4 covers the roll grid once, at 4 other settings.
    for start in range(0, 12, 4):
        block = points[start : start + 4]
        assert [p["roll_deg"] for p in block] == [-180.0, -90.0, 0.0, 90.0]
        assert len({p["mu"] for p in block}) == 4
    by_point = sweep_points(design.model_copy(update={"order": "point"}))
    assert sorted(map(str, by_point)) == sorted(map(str, points))
    assert [p["roll_deg"] for p in by_point[:3]] == [-180.0] * 3


def test_grid_rolls_through_the_environment_fill_one_bin_each():
    # The table's roll is the environment's (through radians: -105 comes back as
    # -105.00000000000001); each value of the 15 deg grid must land in its own bin.
    rolls = parse_param("roll_deg=-180:180:15")[1].values
    rows = [
        {"roll_deg": PARAMETERS["roll_deg"].effective(environment_for("one-bend", {"roll_deg": v}))}
        | {"converged": True}
        for v in rolls
    ]
    assert [b["n"] for b in roll_bins(rows)] == [1] * 24
