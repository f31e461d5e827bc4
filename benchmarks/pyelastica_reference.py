"""PyElastica 1.0's own step on the graded test rod: the reference the fused kernels match.

A graded rod (6 elements of 6 mm at 200 MPa, 12 of 1.67 mm at 15 MPa, 2.2 mm across),
node 0 and element 0 clamped (``OneEndFixedBC``), a constant material torque on the tip
element, 400 steps of 2 us through PyElastica's ``CosseratRod`` and ``PositionVerlet``.
PyElastica's material matrices are overwritten element by element with the project's
:class:`~continuum_servo.sim.physics.rod.RodArrays` (its constructor is uniform).

``--write`` stores the rod's inputs and PyElastica's final positions and directors in
``tests/data/pyelastica_graded_rod.npz``, which ``tests/test_physics.py`` checks the
fused kernels against (PyElastica's kernels take some 25 s of CPU to compile in a fresh
process: too much for every test run on a fresh clone). Without ``--write`` it reruns
PyElastica and prints the largest difference from the stored file (0 on the same
PyElastica and numpy).

    PYTHONPATH=src python benchmarks/pyelastica_reference.py [--write]
"""

from __future__ import annotations

import argparse
from importlib.metadata import version
from pathlib import Path

import numpy as np

from continuum_servo.sim.physics.rod import RodArrays

OUT = Path(__file__).resolve().parent.parent / "tests" / "data" / "pyelastica_graded_rod.npz"
INPUTS = {
    "rest_lengths": np.r_[np.full(6, 6e-3), np.full(12, 20e-3 / 12)],
    "youngs_pa": np.r_[np.full(6, 200e6), np.full(12, 15e6)],
    "shear_pa": np.r_[np.full(6, 200e6), np.full(12, 15e6)] / 2.9,
    "inertia_scale": np.float64(1.0),
    "radius_m": np.float64(1.1e-3),
    "density_kg_m3": np.float64(1200.0),
    "tip_torque": np.array([2e-5, 1e-4, 3e-6]),
    "dt_s": np.float64(2e-6),
    "steps": np.int64(400),
}


def graded_rod(inputs: dict[str, np.ndarray]) -> RodArrays:
    """The project's rod for ``inputs`` (as ``tests/test_physics.py`` builds it from them)."""
    ones = np.ones(inputs["youngs_pa"].size)
    return RodArrays(
        inputs["rest_lengths"],
        inputs["youngs_pa"],
        inputs["shear_pa"],
        radius_m=float(inputs["radius_m"]),
        density_kg_m3=float(inputs["density_kg_m3"]),
        inertia_scale=float(inputs["inertia_scale"]),
        axial_scale=ones,
        torsion_scale=ones,
    )


def pyelastica_run(inputs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """PyElastica's positions (3, N + 1) and directors (3, 3, N) after ``steps`` steps."""
    import elastica

    rod = graded_rod(inputs)
    n = rod.n_elements
    position = np.zeros((3, n + 1))
    position[2] = np.r_[0.0, np.cumsum(rod.rest_lengths)]
    torque = inputs["tip_torque"]

    class Sim(elastica.BaseSystemCollection, elastica.Constraints, elastica.Forcing):
        pass

    class TipTorque(elastica.NoForces):
        def apply_torques(self, system, time=0.0):  # type: ignore[no-untyped-def]
            system.external_torques[:, -1] += torque

    ref = elastica.CosseratRod.straight_rod(
        n,
        np.zeros(3),
        np.array([0.0, 0.0, 1.0]),
        np.array([1.0, 0.0, 0.0]),
        float(position[2, -1]),
        float(inputs["radius_m"]),
        float(inputs["density_kg_m3"]),
        youngs_modulus=200e6,
        shear_modulus=200e6 / 2.9,
        position=position,
    )
    for k in range(n):
        ref.shear_matrix[:, :, k] = np.diag(rod.shear[:, k])
        ref.mass_second_moment_of_inertia[:, :, k] = np.diag(rod.inertia[:, k])
        ref.inv_mass_second_moment_of_inertia[:, :, k] = np.diag(1.0 / rod.inertia[:, k])
    for k in range(n - 1):
        ref.bend_matrix[:, :, k] = np.diag(rod.bend[:, k])
    np.testing.assert_allclose(ref.mass, rod.mass, rtol=1e-12)
    sim = Sim()
    sim.append(ref)
    sim.constrain(ref).using(
        elastica.OneEndFixedBC, constrained_position_idx=(0,), constrained_director_idx=(0,)
    )
    sim.add_forcing_to(ref).using(TipTorque)
    sim.finalize()
    stepper = elastica.PositionVerlet()
    t = 0.0
    for _ in range(int(inputs["steps"])):
        t = stepper.step(sim, t, float(inputs["dt_s"]))
    return ref.position_collection.copy(), ref.director_collection.copy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help=f"store the reference in {OUT}")
    args = parser.parse_args()
    x, q = pyelastica_run(INPUTS)
    if args.write:
        np.savez(OUT, **INPUTS, position=x, directors=q, pyelastica=version("pyelastica"))
        print(f"wrote {OUT} (PyElastica {version('pyelastica')})")
        return
    stored = np.load(OUT)
    print(
        f"PyElastica {version('pyelastica')} against {OUT.name} "
        f"(PyElastica {stored['pyelastica']}):"
    )
    print(f"  positions: largest difference {np.abs(x - stored['position']).max():.3g} m")
    print(f"  directors: largest difference {np.abs(q - stored['directors']).max():.3g}")


if __name__ == "__main__":
    main()
