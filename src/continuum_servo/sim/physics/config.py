"""Parameters of the physics plant: the rod, the tube, the tendons and the integrator.

The ``[physics]`` table of an environment file (docs/physics.md). The tube's bends come
from the environment's ``bends``; everything here has a default measured or taken from
the rig's published dimensions (a 2.2 mm catheter in a 3.0 mm nylon tube).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from continuum_servo.config import FrozenModel

__all__ = ["SHAFT_PRESETS", "PhysicsConfig"]

SHAFT_PRESETS: dict[str, float] = {"polymer": 1.0, "braided": 10.0}
"""Torsional stiffness of the shaft relative to a plain polymer tube (``G J``, G = E / 2(1+nu)).

A braided shaft's wire braid resists twist far more than bending; x10 sits inside the
x5 to x20 of commercial braided catheters (feasibility study, issue 17)."""


class PhysicsConfig(FrozenModel):
    """The ``[physics]`` table: a Cosserat rod in a tube (docs/physics.md).

    Lengths in mm, moduli in MPa, forces in N, times in s (SI inside the solver).
    """

    tendon_routing: Literal["coil", "lumen"] = "lumen"
    shaft: Literal["polymer", "braided"] | float = "polymer"
    catheter_length_mm: float = Field(default=1000.0, gt=50.0, le=5000.0)
    modelled_length_mm: float = Field(default=300.0, gt=30.0, le=2000.0)
    shaft_diameter_mm: float = Field(default=2.2, gt=0.2, le=20.0)
    bore_mm: float = Field(default=3.0, gt=0.2, le=50.0)
    shaft_modulus_mpa: float = Field(default=200.0, gt=0.1, le=1e5)
    tip_modulus_mpa: float = Field(default=15.0, gt=0.1, le=1e5)
    poisson: float = Field(default=0.45, ge=0.0, le=0.5)
    density_kg_m3: float = Field(default=1200.0, gt=10.0, le=2e4)
    straight_mm: float = Field(default=30.0, ge=0.0, le=1000.0)
    section_elements: int = Field(default=12, ge=11, le=200)
    shaft_element_mm: float = Field(default=6.0, gt=0.2, le=100.0)
    tip_mass_g: float = Field(default=0.05, ge=0.0, le=100.0)
    wall_friction: float = Field(default=0.2, ge=0.0, le=2.0)
    tendon_compliance_mm_per_n: float = Field(default=0.06, gt=0.0, le=10.0)
    tendon_damping_n_s_per_m: float = Field(default=0.25, ge=0.0, le=1e3)
    pretension_n: float = Field(default=0.5, ge=0.0, le=50.0)
    mount_roll_deg: float | None = Field(default=None, gt=-180.0, le=180.0)
    dt_s: float = Field(default=1.35e-5, gt=1e-8, le=1e-2)
    inertia_scale: float = Field(default=100.0, ge=1.0, le=1e4)
    shaft_axial_scale: float = Field(default=1.0, gt=0.0, le=1.0)
    damping_per_s: float = Field(default=300.0, ge=0.0, le=1e5)
    rotational_damping_per_s: float = Field(default=60.0, ge=0.0, le=1e5)
    settle_s: float = Field(default=0.6, ge=0.0, le=30.0)
    tendon_stick_n_per_m2: float = Field(default=2e6, gt=0.0, le=1e9)
    sheath_stick_n_per_m: float = Field(default=3e4, gt=0.0, le=1e9)

    @property
    def shaft_torsion_factor(self) -> float:
        """Factor on the polymer shaft's ``G J`` (a preset name, or the number given)."""
        if isinstance(self.shaft, str):
            return SHAFT_PRESETS[self.shaft]
        return float(self.shaft)
