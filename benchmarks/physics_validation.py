"""The physics plant's measured behaviour (docs/physics.md, "Validation").

For the three fixtures and both tendon routings, and beside them the effect model:

- the small-signal ``M`` (rotation, scale, anisotropy) at rest and under a 0.5 mm pull of
  each pair, for positive and negative probe steps (:mod:`continuum_servo.sim.physics.probe`);
- the roll of the shaft at the exit and the tension reaching the tip when each tendon is
  pulled alone by 0.8 mm (and a braided shaft in lumen routing), beside the capstan law
  ``exp(-mu W)`` over the rod's tendon polyline (with the sheath in coil routing), both
  while the motor still pulls (frame 5, all points slipping) and after 25 frames
  (``--roll-only``: only these);
- the hysteresis loop of pair 0 under a 0.8 mm triangle at 1 mm/s: its width (tip angle
  at the zero crossings) and the dead band after the reversal (motor travel, % of 2 A,
  before the tip has moved 2 % of the loop's height back);
- with ``--stability``, one-bend (lumen) for 70 s under a slow figure of eight;
- with ``--chatter`` (alone), the tip's motion step by step with the motors held (both
  routings; ``--stick K`` sets the friction springs' ``tendon_stick_n_per_m2``);
- with ``--slip`` (alone), why the lumen tendons perpendicular to the bend keep more
  tension at the tip than the law: their point states, the law signed by the slips, and
  the antagonist's tension and the section's bend under a single pull (:func:`_slip`);
- with ``--capstan K ...`` (alone), the capstan loss under a pure stretch for each
  friction-spring stiffness ``K``: the settled one-bend rod (lumen) held still, every
  tendon loaded from slack to 1 N at the motor in 50 steps; the tension reaching the tip
  against the law ``exp(-mu W)`` over the tendon's polyline, and the share of its points
  slipping.

    PYTHONPATH=src python benchmarks/physics_validation.py [--out FILE.json] [--stability]
        [--env NAME ...] [--routing coil|lumen ...]
    PYTHONPATH=src python benchmarks/physics_validation.py --stability-only [--out FILE.json]
    PYTHONPATH=src python benchmarks/physics_validation.py --chatter [--stick K] [--out FILE.json]
    PYTHONPATH=src python benchmarks/physics_validation.py --capstan 1e5 1e6 2e6 [--out FILE.json]
    PYTHONPATH=src python benchmarks/physics_validation.py --slip [--env NAME ...] [--out FILE.json]
    PYTHONPATH=src python benchmarks/physics_validation.py --markdown FILE.json

``--physics KEY=VALUE`` (repeatable) sets fields of every physics environment's
``[physics]`` table, for example ``--physics tendon_stick_n_per_m2=1e5 --physics
dt_s=1.4e-5`` (the defaults before session 6).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.sim.physics.probe import (
    hysteresis_sweep,
    quiet_copy,
    small_signal_map,
    step_frames,
)

ENVS = ("no-bend", "one-bend", "two-bend")


OVERRIDES: dict[str, float] = {}
"""``--physics KEY=VALUE``: fields of every physics environment's ``[physics]`` table."""


def _env(name: str, plant: str, **physics: object):  # type: ignore[no-untyped-def]
    env = load_environment(name).with_plant(plant)
    if plant == "physics":
        physics = {**OVERRIDES, **physics}
    if physics:
        # Validated (model_copy would not): a bad --physics value fails, naming the field.
        physics_cfg = type(env.physics).model_validate(env.physics.model_dump() | physics)
        env = env.model_copy(update={"physics": physics_cfg})
    return env


def _m_rows(sim: SimulatedCatheter, skip: bool = False) -> dict[str, dict[str, float]]:
    rows: dict[str, dict[str, float]] = {}
    if skip:
        return rows
    n = sim.section.n_tendons
    for label, bias in (("rest", None), ("pair0 +0.5", 0), ("pair1 +0.5", 1)):
        probe_sim = sim
        if bias is not None:
            from continuum_servo.sim.physics.probe import quiet_copy

            probe_sim = quiet_copy(sim)
            q = np.zeros(n)
            q[bias], q[(bias + n // 2) % n] = 0.5, -0.5
            step_frames(probe_sim, q, 20)
        for sign, m in small_signal_map(probe_sim).items():
            rows[f"{label} {sign}"] = {
                "rotation_deg": round(m.rotation_deg, 1),
                "scale": round(m.scale, 3),
                "anisotropy": round(m.anisotropy, 2),
            }
    return rows


def _roll_rows(sim: SimulatedCatheter) -> list[dict[str, float]]:
    from continuum_servo.sim.physics.probe import quiet_copy

    rows = []
    for i in range(sim.section.n_tendons):
        twin = quiet_copy(sim)
        q = np.zeros(sim.section.n_tendons)
        q[i] = 0.8
        # While the motor still reels in (4 mm/s: 0.8 mm after 6 frames), every point
        # slips; once it holds, the rod settles with the points stuck.
        step_frames(twin, q, 5)
        plant = twin._plant
        pulling = {
            "motor_mm": round(float(plant.q_motor_mm[i]), 3),
            "tip_fraction": round(float(plant.tension_n[i] / plant.motor_tension_n[i]), 3),
            "capstan_law": round(_capstan_law(plant)[i], 3),
        }
        step_frames(twin, q, 20)
        rows.append(
            {
                "tendon": i,
                "roll_deg": round(math.degrees(plant.shaft_roll_rad), 1),
                "motor_tension_n": round(float(plant.motor_tension_n[i]), 3),
                "tip_fraction": round(float(plant.tension_n[i] / plant.motor_tension_n[i]), 3),
                "capstan_law": round(_capstan_law(plant)[i], 3),
                "pulling": pulling,
            }
        )
    return rows


def _capstan_law(plant) -> list[float]:  # type: ignore[no-untyped-def]
    """``exp(-mu (W_0 + W_i))`` per tendon over the rod's current polyline (and sheath)."""
    from continuum_servo.sim.physics import mechanics as mech

    par = plant.model.params
    turns = plant.model.tendon_turns(plant.state[0], plant.state[2])
    return [math.exp(-par[mech.P_MU_T] * (par[mech.P_W0] + w)) for w in turns]


def _loop(sim: SimulatedCatheter) -> dict[str, float]:
    amp = 0.8
    q, bend = hysteresis_sweep(sim, amplitude_mm=amp, rate_mm_s=1.0)
    n_up = round(amp / (1.0 / 30))
    down = slice(n_up, n_up + 2 * n_up)
    up = slice(n_up + 2 * n_up, None)

    def at_zero(seg: slice) -> float:
        qq, bb = q[seg], bend[seg]
        k = int(np.argmin(np.abs(qq)))
        return float(bb[k])

    width = at_zero(down) - at_zero(up)
    height = float(bend.max() - bend.min())
    # Dead band after the reversal at +A: motor travel until the tip has come back 2 %.
    qd, bd = q[down], bend[down]
    moved = np.nonzero(bd[0] - bd > 0.02 * height)[0]
    dead = float(q[n_up - 1] - qd[moved[0]]) if moved.size else float("nan")
    return {
        "width_deg": round(abs(width), 1),
        "height_deg": round(height, 1),
        "dead_band_pct": round(100 * dead / (2 * amp), 0),
    }


def _stability() -> dict[str, float]:
    """One-bend (lumen), 70 s of a slow figure of eight near the limits: the largest node
    speed and wall penetration over the run (every frame), when the speed peaked, and the
    median of the frames' largest node speeds."""
    env = _env("one-bend", "physics")
    sim = SimulatedCatheter(env, seed=0)
    plant = sim._plant
    speeds, worst_pen, t0 = [], -math.inf, time.process_time()
    for k in range(70 * 30):
        t = k / 30
        q = 0.7 * np.array([math.sin(0.5 * t), math.sin(t), -math.sin(0.5 * t), -math.sin(t)])
        step_frames(sim, q, 1)
        speeds.append(float(np.linalg.norm(plant.state[1], axis=0).max()))
        worst_pen = max(worst_pen, float(plant.state[8].max()))
        if (k + 1) % 300 == 0:  # every 10 s simulated: the run so far
            print(f"{t + 1 / 30:.1f} s: max speed {max(speeds):.4f} m/s, ", end="")
            print(f"deepest {1e6 * worst_pen:.1f} um, finite", np.isfinite(plant.state[0]).all())
    gap = plant.model.params[3]
    return {
        "finite": bool(np.all(np.isfinite(plant.state[0]))),
        "max_node_speed_m_s": round(max(speeds), 4),
        "max_speed_at_s": round((int(np.argmax(speeds)) + 1) / 30, 2),
        "median_frame_max_speed_m_s": round(float(np.median(speeds)), 4),
        "max_wall_penetration_um": round(1e6 * worst_pen, 1),
        "bore_gap_um": round(1e6 * gap, 1),
        "cpu_s": round(time.process_time() - t0, 1),
    }


def _kinetic_j(plant) -> float:  # type: ignore[no-untyped-def]
    """Translational plus rotational kinetic energy of the rod (J)."""
    v, w = plant.state[1], plant.state[3]
    inertia = plant.model.rod.inertia
    return float(0.5 * (plant.model.rod.mass * (v * v).sum(axis=0)).sum()) + float(
        0.5 * (inertia * w * w).sum()
    )


def _chatter(stick: float | None) -> dict[str, dict[str, float]]:
    """One-bend, both routings, hunting off, motors held (at 0, then 1 s after a pull): the
    tip's largest excursion from its mean over 4000 fused steps (56 ms), recorded step by
    step, the dominant frequency of its axial motion, the largest node speed, and the
    rod's kinetic energy at the first and the last step."""
    out = {}
    extra = {} if stick is None else {"tendon_stick_n_per_m2": stick}
    for routing in ("lumen", "coil"):
        env = _env("one-bend", "physics", tendon_routing=routing, **extra)
        sim = quiet_copy(SimulatedCatheter(env, seed=0))
        plant = sim._plant
        for label, q in (("rest", np.zeros(4)), ("held after a pull", [0.35, 0.7, -0.35, -0.7])):
            step_frames(sim, np.asarray(q), 30)
            tip, speed, kinetic = [], 0.0, []
            for _ in range(4000):
                plant.model.run(plant.state, plant._q_rod_m, plant._q_rod_m, 1)
                tip.append(plant.state[0][:, -1].copy())
                speed = max(speed, float(np.linalg.norm(plant.state[1], axis=0).max()))
                kinetic.append(_kinetic_j(plant))
            dev = np.array(tip) - np.mean(tip, axis=0)
            spectrum = np.abs(np.fft.rfft(dev[:, 2]))[1:]
            freqs = np.fft.rfftfreq(len(dev), plant.model.dt_s)[1:]
            out[f"{routing}, {label}"] = {
                "tip_excursion_um": float(f"{1e6 * float(np.linalg.norm(dev, axis=1).max()):.3g}"),
                "axial_peak_hz": round(float(freqs[spectrum.argmax()]), 0),
                "max_node_speed_m_s": float(f"{speed:.3g}"),
                "kinetic_first_j": float(f"{kinetic[0]:.3g}"),
                "kinetic_last_j": float(f"{kinetic[-1]:.3g}"),
            }
            print(routing, label, json.dumps(out[f"{routing}, {label}"]), flush=True)
    return out


def _capstan(stiffnesses: list[float]) -> dict[str, dict[str, float]]:
    """The capstan loss under a pure stretch, per friction-spring stiffness (module doc)."""
    from continuum_servo.sim.physics import mechanics as mech

    plant = SimulatedCatheter(_env("one-bend", "physics"), seed=0)._plant
    model = plant.model
    x, q = plant.state[0], plant.state[2]
    n_t = model.betas.size
    n_pre, m, c_n = mech.chain_size(q.shape[2], model.first)
    turns = model.tendon_turns(x, q)
    out = {}
    for stick in stiffnesses:
        tens = (
            np.zeros(n_t), np.zeros((n_t, n_pre)), np.zeros((n_t, m)), np.zeros(n_t),
            model.anchors(x, q, 0.0, 0.0), np.zeros((n_t, c_n)), np.zeros((n_t, c_n)),
        )  # fmt: skip
        par = model.params.copy()
        par[mech.P_TENSION_CONTROL] = 1.0
        par[mech.P_K_STICK] = stick
        forces, torques = np.zeros_like(x), np.zeros((3, q.shape[2]))
        work = mech.tendon_workspace(n_t, q.shape[2], model.first, n_pre)
        for k in range(50):
            forces[:], torques[:] = 0.0, 0.0
            tens[0][:] = (k + 1) / 50
            mech.tendon_step(
                x, q, model.rod.rest_lengths, model.rod.mass, model.betas, np.zeros(n_t), 0.0,
                par, forces, torques, tens, np.zeros(n_t), work,
            )  # fmt: skip
        law = [math.exp(-par[mech.P_MU_T] * (par[mech.P_W0] + w)) for w in turns]
        out[f"k_s {stick:g}"] = {
            "tip_fraction": [round(float(v), 4) for v in tens[2][:, -1]],
            "capstan_law": [round(v, 4) for v in law],
            "slipping_pct": round(100 * float((tens[5][:, 1:] != 0).mean()), 0),
        }
        print(f"k_s {stick:g}", json.dumps(out[f"k_s {stick:g}"]), flush=True)
    return out


def _slip(names: list[str]) -> dict[str, dict[str, object]]:
    """Why a lumen tendon perpendicular to the bend keeps more tension than the law.

    For each fixture (lumen, polymer and braided shaft), tendon 0 (in the bend plane) and
    tendon 1 (perpendicular) pulled alone by 0.8 mm, as in the roll table: at frame 5 (the
    motor still reeling in) each chain point's state (``i``: slipping toward the motor,
    ``o``: away from it, ``s``: stuck; motor to tip), the wraps of the points slipping
    each way, the tip's share of the motor's tension beside the law ``exp(-mu W)`` and
    the law signed by the slips, ``exp(-mu (W_in - W_out))``, bracketed by the stuck
    points' cones (``exp(-+mu W_stuck)``); and from frame 1 to frame 8 the section's bend
    toward the tendons (d1, d2), the shaft's roll, every tendon's tension at the motor
    and at the tip, and the pulled tendon's path through the section.
    """
    from continuum_servo.sim.physics import mechanics as mech

    names_of = {mech.SLIP_IN: "i", mech.SLIP_OUT: "o", mech.STICK: "s"}
    out: dict[str, dict[str, object]] = {}
    for name in names:
        for shaft in ("polymer", "braided"):
            env = _env(name, "physics", tendon_routing="lumen", shaft=shaft)
            sim = SimulatedCatheter(env, seed=0)
            for i in (0, 1):
                twin = quiet_copy(sim)
                plant, model = twin._plant, twin._plant.model
                q = np.zeros(sim.section.n_tendons)
                q[i] = 0.8
                step_frames(twin, q, 1)
                n_sec = model.rod.n_elements - model.n_shaft + 1  # the section's segments
                path1 = float(
                    model.segment_lengths(plant.state[0], plant.state[2])[i, -n_sec:].sum()
                )
                step_frames(twin, q, 4)
                x, qq = plant.state[0], plant.state[2]
                mode = plant.state[13][i]
                pts = model.tendon_points(x, qq)[i]
                u = np.diff(pts, axis=1)
                u /= np.linalg.norm(u, axis=0)
                inc = np.concatenate([qq[2, :, model.first][:, None], u[:, :-1]], axis=1)
                turn = 2 * np.arctan2(
                    np.linalg.norm(inc - u, axis=0), np.linalg.norm(inc + u, axis=0)
                )
                n_pre = plant.state[6].shape[1]
                ang = np.r_[0.0, model.params[mech.P_W0], np.zeros(n_pre - 1), turn]
                mu = model.params[mech.P_MU_T]
                w_in, w_out = ang[mode == mech.SLIP_IN].sum(), ang[mode == mech.SLIP_OUT].sum()
                w_st = ang[1:][mode[1:] == mech.STICK].sum()
                signed = math.exp(-mu * (w_in - w_out))
                share = float(plant.tension_n[i] / plant.motor_tension_n[i])
                bracket = [signed * math.exp(-mu * w_st), signed * math.exp(mu * w_st)]
                row: dict[str, object] = {
                    "states_frame5": "".join(names_of[float(v)] for v in mode[1:]),
                    "w_in_deg": round(math.degrees(w_in), 1),
                    "w_out_deg": round(math.degrees(w_out), 1),
                    "tip_fraction_frame5": round(share, 3),
                    "capstan_law": round(math.exp(-mu * ang.sum()), 3),
                    "signed_law": round(signed, 3),
                    "signed_law_bracket": [round(v, 3) for v in bracket],
                }
                step_frames(twin, q, 3)
                lengths = model.segment_lengths(plant.state[0], plant.state[2])
                path8 = float(lengths[i, -n_sec:].sum())
                bend = np.degrees(plant.bending_tendon_rad)
                row["bend_toward_tendons_deg_frame8"] = np.round(bend, 2).tolist()
                row["roll_deg_frame8"] = round(math.degrees(plant.shaft_roll_rad), 2)
                row["motor_tension_n_frame8"] = np.round(plant.motor_tension_n, 3).tolist()
                row["tip_tension_n_frame8"] = np.round(plant.tension_n, 3).tolist()
                row["section_path_change_um_frames1_8"] = round(1e6 * (path8 - path1), 1)
                out[f"{name} lumen {shaft} tendon {i}"] = row
                print(name, shaft, i, json.dumps(row), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    parser.add_argument("--stability", action="store_true", help="also the 70 s run")
    parser.add_argument("--chatter", action="store_true", help="only the held tip's motion")
    parser.add_argument("--stick", type=float, default=None, help="k_s for --chatter (N/m^2)")
    parser.add_argument(
        "--capstan", type=float, nargs="+", default=None, help="only the pure-stretch capstan"
    )
    parser.add_argument("--markdown", default=None, help="only print the tables of this JSON")
    parser.add_argument("--m-only", action="store_true", help="only the small-signal M")
    parser.add_argument("--no-m", action="store_true", help="everything but the M")
    parser.add_argument("--roll-only", action="store_true", help="only the single-tendon pulls")
    parser.add_argument("--env", action="append", default=None, help="fixtures (repeatable)")
    parser.add_argument(
        "--routing", action="append", default=None, help="tendon routings (default both)"
    )
    parser.add_argument("--stability-only", action="store_true", help="only the 70 s run")
    parser.add_argument(
        "--slip", action="store_true", help="only the perpendicular tendons' slip (lumen)"
    )
    parser.add_argument(
        "--physics", action="append", default=[], help="KEY=VALUE of [physics] (repeatable)"
    )
    args = parser.parse_args()
    OVERRIDES.update({k: float(v) for k, v in (item.split("=", 1) for item in args.physics)})
    if args.chatter or args.capstan or args.slip:
        if args.slip:
            alone = _slip(args.env or ["one-bend", "two-bend"])
        else:
            alone = _chatter(args.stick) if args.chatter else _capstan(args.capstan)
        if args.out:
            with open(args.out, "w", encoding="utf-8") as fh:
                json.dump(alone, fh, indent=1)
        return
    if args.markdown:
        with open(args.markdown, encoding="utf-8") as fh:
            print(markdown(json.load(fh)), end="")
        return
    results: dict[str, object] = {}
    routings = args.routing or ["coil", "lumen"]
    for name in [] if args.stability_only else args.env or ENVS:
        effects = SimulatedCatheter(_env(name, "effects"), seed=0)
        if args.m_only:
            results[f"{name} effects"] = {"M": _m_rows(effects)}
            for routing in routings:
                sim = SimulatedCatheter(_env(name, "physics", tendon_routing=routing), seed=0)
                results[f"{name} {routing}"] = {"M": _m_rows(sim)}
                print(name, routing, json.dumps(results[f"{name} {routing}"]), flush=True)
            continue
        if not args.roll_only:
            results[f"{name} effects"] = {"M": _m_rows(effects, args.no_m), "loop": _loop(effects)}
            print(name, "effects", json.dumps(results[f"{name} effects"]), flush=True)
        for routing in routings:
            sim = SimulatedCatheter(_env(name, "physics", tendon_routing=routing), seed=0)
            if args.roll_only:
                results[f"{name} {routing}"] = {"roll": _roll_rows(sim)}
                print(name, routing, json.dumps(results[f"{name} {routing}"]), flush=True)
                continue
            entry = {"M": _m_rows(sim, args.no_m), "roll": _roll_rows(sim), "loop": _loop(sim)}
            results[f"{name} {routing}"] = entry
            print(name, routing, json.dumps(entry), flush=True)
        if name != "no-bend" and "lumen" in routings:
            braided = SimulatedCatheter(_env(name, "physics", shaft="braided"), seed=0)
            results[f"{name} lumen braided"] = {"roll": _roll_rows(braided)}
            print(name, "braided", json.dumps(results[f"{name} lumen braided"]), flush=True)
    if args.stability or args.stability_only:
        results["stability one-bend lumen 70 s"] = _stability()
        print(json.dumps(results["stability one-bend lumen 70 s"]), flush=True)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)


def markdown(results: dict) -> str:  # type: ignore[type-arg]
    """The tables of docs/physics.md from a results JSON."""
    lines = ["| plant | probe point | rotation + / - (deg) | scale + / - | anisotropy + / - |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for key, entry in results.items():
        for point in ("rest", "pair0 +0.5", "pair1 +0.5"):
            if not entry.get("M"):
                continue
            p, m = entry["M"][f"{point} +"], entry["M"][f"{point} -"]
            lines.append(
                f"| {key} | {point} | {p['rotation_deg']} / {m['rotation_deg']} | "
                f"{p['scale']} / {m['scale']} | {p['anisotropy']} / {m['anisotropy']} |"
            )
    lines += ["", "| plant | roll per tendon 0..3 (deg) | motor tension (N) | tip / motor | law |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for key, entry in results.items():
        if "roll" in entry:
            rows = entry["roll"]
            roll = ", ".join(f"{r['roll_deg']:+.1f}" for r in rows)
            tension = ", ".join(f"{r['motor_tension_n']:.2f}" for r in rows)
            frac = ", ".join(f"{r['tip_fraction']:.2f}" for r in rows)
            law = ", ".join(f"{r['capstan_law']:.2f}" for r in rows)
            lines.append(f"| {key} | {roll} | {tension} | {frac} | {law} |")
    lines += ["", "| plant | loop width (deg) | loop height (deg) | dead band (% of 2A) |"]
    lines.append("| --- | --- | --- | --- |")
    for key, entry in results.items():
        if "loop" in entry:
            lp = entry["loop"]
            lines.append(
                f"| {key} | {lp['width_deg']} | {lp['height_deg']} | {lp['dead_band_pct']:.0f} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
