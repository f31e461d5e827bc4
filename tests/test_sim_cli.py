"""The simulator's CLI commands: envs and snapshot."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from continuum_servo.cli import main
from continuum_servo.sim import SimulatedCatheter, load_environment


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


def test_envs_lists_presets_with_effective_parameters(capsys, tmp_path: Path):
    path = tmp_path / "mine.toml"
    path.write_text("roll_deg = -45\n[[bends]]\nangle_deg = 30\nradius_mm = 50\n")
    code, out, _ = _run(["envs", "--env", str(path)], capsys)
    assert code == 0
    for name in ("no-bend", "one-bend", "two-bend", "mine"):
        assert f"{name}:" in out
    for name in ("no-bend", "one-bend", "two-bend"):
        summary = load_environment(name).effects.summary()
        block = out.split(f"{name}:", 1)[1]
        assert f"roll:       {summary['roll']}" in block.split("\n\n")[0]
        assert f"gain:       {summary['gain']}" in block
    assert "roll:       -45.0 deg" in out.split("mine:", 1)[1]
    assert "30 deg / R 50 mm" in out


def test_snapshot_writes_the_view_at_rest(capsys, tmp_path: Path):
    out_png = tmp_path / "view.png"
    code, out, _ = _run(
        ["snapshot", "--env", "one-bend", "--out", str(out_png), "--seed", "4"], capsys
    )
    assert code == 0 and "wrote" in out
    image = cv2.imread(str(out_png), cv2.IMREAD_UNCHANGED)
    expected = SimulatedCatheter(load_environment("one-bend"), seed=4).reset(seed=4)
    assert np.array_equal(image, expected)


def test_snapshot_with_a_texture_file(capsys, tmp_path: Path):
    tex = tmp_path / "tex.png"
    cv2.imwrite(str(tex), np.tile(np.arange(256, dtype=np.uint8), (256, 1)))
    out_png = tmp_path / "view.png"
    code, _, _ = _run(
        ["snapshot", "--env", "no-bend", "--out", str(out_png), "--texture", str(tex)], capsys
    )
    assert code == 0
    image = cv2.imread(str(out_png), cv2.IMREAD_GRAYSCALE)
    # The horizontal ramp shows: each pixel of the right half is brighter than its mirror
    # image on the left (the fall-off is symmetric), the marker's pixels apart.
    right, left = image[:, 200:].astype(int), image[:, 199::-1].astype(int)
    assert np.median(right - left) > 5


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--env", "three-bend"], "unknown environment 'three-bend'"),
        (["--env", "one-bend", "--out", "OUT.jpg"], "--out"),
        (["--env", "one-bend", "--out", "nodir/x.png"], "--out: directory"),
        (["--env", "one-bend", "--texture", "BAD"], "--texture"),
        (["--env", "BADTOML"], "bad.toml: field 'roll_deg'"),
        (["--env", "one-bend", "--seed", "abc"], "--seed"),
    ],
)
def test_snapshot_bad_inputs_exit_2_with_one_line(capsys, tmp_path: Path, args, needle):
    (tmp_path / "bad.toml").write_text("roll_deg = 500\n")
    (tmp_path / "bad.png").write_text("not an image")
    subst = {
        "OUT.jpg": str(tmp_path / "x.jpg"),
        "nodir/x.png": str(tmp_path / "nodir" / "x.png"),
        "BAD": str(tmp_path / "bad.png"),
        "BADTOML": str(tmp_path / "bad.toml"),
    }
    argv = ["snapshot", *(subst.get(a, a) for a in args)]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "ok.png")]
    code, _, err = _run(argv, capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and needle in err
    assert "Traceback" not in err
