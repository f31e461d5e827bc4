"""The simulated catheter in a tortuous path, and its endoscope camera.

Contract (docs/architecture.md, "Simulator")::

    env = load_environment("one-bend")   # preset name or TOML file
    sim = SimulatedCatheter(env, seed=0)
    frame = sim.reset(seed=0)            # uint8 (H, W); (H, W, 3) BGR for a dot marker
    frame = sim.step(q_setpoint_mm)      # shape (n,), one camera frame (1 / fps s)

docs/simulator.md describes the model and the presets; docs/faults.md the fault injection
(``FaultyCatheter``, ``faults_from_spec``).
"""

from continuum_servo.sim.catheter import SimulatedCatheter
from continuum_servo.sim.environment import (
    PHYSICS,
    PHYSICS_FIT,
    PRESETS,
    Bend,
    CameraConfig,
    Effects,
    Environment,
    FrictionConfig,
    PathPhysics,
    RobotConfig,
    SceneConfig,
    derive_effects,
    load_environment,
)
from continuum_servo.sim.fault_config import (
    CAMERA_FAULTS,
    FaultConfig,
    FaultSchedule,
    SlackTendon,
    environment_with_faults,
)
from continuum_servo.sim.fault_spec import faults_from_spec
from continuum_servo.sim.faults import FaultyCatheter

__all__ = [
    "CAMERA_FAULTS",
    "PHYSICS",
    "PHYSICS_FIT",
    "PRESETS",
    "Bend",
    "CameraConfig",
    "Effects",
    "Environment",
    "FaultConfig",
    "FaultSchedule",
    "FaultyCatheter",
    "FrictionConfig",
    "PathPhysics",
    "RobotConfig",
    "SceneConfig",
    "SimulatedCatheter",
    "SlackTendon",
    "derive_effects",
    "environment_with_faults",
    "faults_from_spec",
    "load_environment",
]
