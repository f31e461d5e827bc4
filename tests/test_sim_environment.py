"""Environments: presets, effects derived from the bends, overrides, bad files."""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from continuum_servo.errors import InputError
from continuum_servo.sim import (
    PHYSICS,
    PHYSICS_FIT,
    PRESETS,
    Environment,
    PathPhysics,
    SimulatedCatheter,
    load_environment,
)


def _expected_effects(
    bend_angles_deg: list[float], radii_mm: list[float], table: PathPhysics = PHYSICS
) -> dict[str, float]:
    """The path model of docs/simulator.md, written out by hand from a coefficient table."""
    bends_rad = sum(math.radians(a) for a in bend_angles_deg)
    residual = math.radians(table.residual_wrap_deg)
    wrap = residual + bends_rad
    strain = sum(
        math.radians(a) * table.shaft_radius_mm / r
        for a, r in zip(bend_angles_deg, radii_mm, strict=True)
    )
    return {
        "wrap_rad": wrap,
        "gain": math.exp(-table.mu * (residual + table.displacement_wrap_per_bend * bends_rad)),
        "roll_rad": math.radians(
            table.base_roll_deg + table.roll_per_bend_deg_per_deg * sum(bend_angles_deg)
        ),
        "roll_drift_rad_per_s": math.radians(table.creep_deg_per_s * strain),
        "backlash_mm": table.backlash_base_mm + 2 * table.lumen_clearance_mm * wrap,
        "hysteresis_mm": table.hysteresis_per_loss_mm * (1 - math.exp(-table.mu * wrap)),
    }


FIXTURES = [
    ("no-bend", [], []),
    ("one-bend", [90.0], [30.0]),
    ("two-bend", [90.0, 90.0], [30.0, 30.0]),
]


@pytest.mark.parametrize(("name", "angles", "radii"), FIXTURES)
def test_presets_derive_their_effects_from_the_bends(name, angles, radii):
    env = load_environment(name)
    assert env is PRESETS[name]
    fx = env.effects
    for key, value in _expected_effects(angles, radii).items():
        assert getattr(fx, key) == pytest.approx(value, rel=1e-12, abs=1e-15), key
    assert env.fixture_distance_mm == 15.0
    assert env.pinhole_camera.width_px == 400 and env.pinhole_camera.height_px == 380


def test_presets_order_the_paper_observations():
    """Roll well below 90 deg without bends; in one bend short of 90 deg through a 70 s
    trial (so backlash can hold an orbit, docs/simulator.md); past 90 deg in two bends.
    More bends lose more gain."""
    fx = [load_environment(n).effects for n in ("no-bend", "one-bend", "two-bend")]
    rolls = [math.degrees(f.roll_rad) for f in fx]
    creep_70s = math.degrees(fx[1].roll_drift_rad_per_s) * 70.0
    assert 55 <= rolls[0] <= 70
    assert 70 <= rolls[1] and rolls[1] + creep_70s < 88
    assert 95 <= rolls[2] <= 150
    assert fx[0].gain > fx[1].gain > fx[2].gain
    assert fx[0].backlash_mm < fx[1].backlash_mm < fx[2].backlash_mm
    assert fx[0].roll_drift_rad_per_s == 0 < fx[1].roll_drift_rad_per_s < fx[2].roll_drift_rad_per_s


def test_explicit_keys_override_every_effect(tmp_path: Path):
    path = tmp_path / "mine.toml"
    path.write_text(
        """
description = "a test path"
roll_deg = -170
roll_drift_deg_per_s = 0.5
anisotropy = 0.2
noise_std = 7.5

[[bends]]
angle_deg = 45
radius_mm = 20

[friction]
mu = 0.1
backlash_mm = 0.05
hysteresis_mm = 0.0

[scene]
marker = "dot"
marker_offset_px = [100, -20]
"""
    )
    env = load_environment(path)
    fx = env.effects
    assert env.name == "mine"
    assert fx.roll_rad == pytest.approx(math.radians(-170))
    assert fx.roll_drift_rad_per_s == pytest.approx(math.radians(0.5))
    assert fx.gain == pytest.approx(math.exp(-0.1 * math.radians(PHYSICS.residual_wrap_deg + 45)))
    assert (fx.backlash_mm, fx.hysteresis_mm, fx.anisotropy, fx.noise_std) == (0.05, 0, 0.2, 7.5)
    assert env.scene.marker == "dot" and env.scene.marker_offset_px == (100.0, -20.0)


def _bends_rolling_to(roll_deg: float) -> list[dict[str, float]]:
    """Equal bends (each at most 360 deg) whose derived roll, unwrapped, is ``roll_deg``."""
    total = (roll_deg - PHYSICS.base_roll_deg) / PHYSICS.roll_per_bend_deg_per_deg
    n = math.ceil(total / 360.0)
    return [{"angle_deg": total / n, "radius_mm": 30.0}] * n


def test_derived_roll_wraps_into_half_open_interval():
    env = Environment(bends=_bends_rolling_to(180.0))
    assert math.degrees(env.effects.roll_rad) == pytest.approx(180.0)
    env = Environment(bends=_bends_rolling_to(220.0))
    assert math.degrees(env.effects.roll_rad) == pytest.approx(-140.0)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("rol_deg = 10\n", "rol_deg"),
        ("[friction]\nmuu = 0.1\n", "friction.muu"),
        ('roll_deg = "a lot"\n', "roll_deg"),
        ("roll_deg = -180\n", "roll_deg"),
        ("roll_deg = 180.5\n", "roll_deg"),
        ("noise_std = -1\n", "noise_std"),
        ("[[bends]]\nangle_deg = 0\nradius_mm = 10\n", "bends.0.angle_deg"),
        ("[scene]\nmarker = 'square'\n", "scene.marker"),
        ("[robot]\nn_tendons = 2.5\n", "robot.n_tendons"),
        ("[friction]\nbacklash_spread = 0.95\n", "friction.backlash_spread"),
        ("[robot]\nhunting_mm = -0.001\n", "robot.hunting_mm"),
        ("[robot]\nhunting_tau_s = 0\n", "robot.hunting_tau_s"),
        ("[camera]\nflicker_std = 0.5\n", "camera.flicker_std"),
        ('effects_fit = "tuned"\n', "effects_fit"),
    ],
)
def test_bad_files_name_the_file_and_the_field(tmp_path: Path, text: str, field: str):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_environment(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg and f"'{field}'" in msg


def test_toml_syntax_and_missing_files_are_one_line_errors(tmp_path: Path):
    path = tmp_path / "broken.toml"
    path.write_text("roll_deg = = 3\n")
    with pytest.raises(InputError, match=r"broken\.toml: invalid TOML") as info:
        load_environment(path)
    assert "\n" not in str(info.value)
    with pytest.raises(InputError, match=r"nothere\.toml: file not found"):
        load_environment(tmp_path / "nothere.toml")
    with pytest.raises(InputError, match="unknown environment 'three-bend'"):
        load_environment("three-bend")


def test_texture_paths_resolve_next_to_the_file_and_are_checked(tmp_path: Path):
    image = np.full((50, 80, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "tex.png"), image)
    (tmp_path / "env.toml").write_text('[scene]\ntexture = "tex.png"\n')
    env = load_environment(tmp_path / "env.toml")
    assert Path(env.scene.texture) == tmp_path / "tex.png"
    (tmp_path / "notimage.png").write_text("hello")
    (tmp_path / "env2.toml").write_text('[scene]\ntexture = "notimage.png"\n')
    with pytest.raises(InputError, match=r"env2.toml: field 'scene.texture'.*notimage.png"):
        load_environment(tmp_path / "env2.toml")
    with pytest.raises(InputError, match=r"^texture: texture '.*missing.png' not found"):
        PRESETS["one-bend"].with_texture(tmp_path / "missing.png")


EXAMPLES = sorted((Path(__file__).parents[1] / "examples" / "environments").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_environment_files_load_and_render(path: Path):
    env = load_environment(path)
    assert env.name == path.stem
    frame = SimulatedCatheter(env, seed=0).step(np.zeros(env.robot.n_tendons))
    assert frame.shape[:2] == (env.camera.height_px, env.camera.width_px)


def test_a_marker_off_the_fixture_is_rejected_at_load(tmp_path: Path):
    path = tmp_path / "far.toml"
    path.write_text("[scene]\nextent_mm = 30\nmarker_offset_px = [150, 0]\n")
    with pytest.raises(InputError, match=r"far\.toml: field 'scene': .*off the 30 mm fixture"):
        load_environment(path)
    path.write_text("[scene]\nextent_mm = 30\nmarker_offset_max_px = 150\n")
    with pytest.raises(InputError, match=r"field 'scene'"):
        load_environment(path)
    path.write_text("[scene]\nextent_mm = 30\nmarker_offset_px = [60, -60]\n")
    assert load_environment(path).scene.extent_mm == 30


@pytest.mark.parametrize(("name", "angles", "radii"), FIXTURES)
def test_effects_fit_physics_derives_the_effects_from_the_refitted_table(name, angles, radii):
    preset = PRESETS[name]
    assert preset.effects_fit == "paper"  # the presets keep the published table
    refit = preset.model_copy(update={"effects_fit": "physics"})
    fx, published = refit.effects, preset.effects
    for key, value in _expected_effects(angles, radii, PHYSICS_FIT).items():
        assert getattr(fx, key) == pytest.approx(value, rel=1e-12, abs=1e-15), key
    # As docs/physics.md says of the physics plant: no roll picked up in the bends and
    # hardly any displacement lost to their wrap (the same roll in every fixture, the gain
    # within 2 % of the straight tube's) ...
    assert math.degrees(fx.roll_rad) == pytest.approx(PHYSICS.base_roll_deg)
    straight = math.exp(-PHYSICS.mu * math.radians(PHYSICS.residual_wrap_deg))
    assert 0.98 * straight < fx.gain <= straight
    # ... while what the physics does not model stays the published model's.
    for key in ("wrap_rad", "roll_drift_rad_per_s", "noise_std", "hunting_mm", "flicker_std"):
        assert getattr(fx, key) == getattr(published, key), key
    if angles:  # in the bends the re-fit changes the roll and the gain
        assert fx.roll_rad != published.roll_rad and fx.gain > published.gain


def test_effects_fit_is_an_environment_file_key(tmp_path: Path):
    path = tmp_path / "fit.toml"
    path.write_text('effects_fit = "physics"\n[[bends]]\nangle_deg = 90\nradius_mm = 30\n')
    env = load_environment(path)
    assert env.effects == PRESETS["one-bend"].model_copy(update={"effects_fit": "physics"}).effects
    assert load_environment("one-bend").effects.roll_rad == pytest.approx(math.radians(80.0))
