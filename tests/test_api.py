"""The small top-level API, and the README's own-loop example run against a synthetic rig.

The rig: a real photograph seen by a camera whose view moves by ``v = s R(psi) J dq``
for a tendon step ``dq`` (an actuation rotated by the path's roll ``psi``). The example
must learn ``theta_hat = -psi`` from the tracker's flow alone.
"""

import math
import re
from pathlib import Path

import cv2
import numpy as np
from skimage import data as skdata

import continuum_servo
from continuum_servo.geometry import rotate, wrap_angle

README = Path(__file__).resolve().parents[1] / "README.md"
PSI_RAD = math.radians(50.0)
GAIN = 0.8


def test_top_level_api_names():
    from continuum_servo import (  # noqa: F401
        ConstantJacobian,
        ControllerConfig,
        FeatureTracker,
        ModelJacobian,
        ServoController,
        ServoLoop,
        make_estimator,
        rotate,
    )

    assert set(continuum_servo.__all__) >= {"ServoLoop", "ConstantJacobian", "make_estimator"}
    assert ServoLoop.__module__ == "continuum_servo.loop"


class _SyntheticRig:
    """Camera and robot in one: the view of a photograph, moved by every tendon step."""

    def __init__(self, jacobian: np.ndarray, frames: int) -> None:
        self.photo = skdata.camera()  # 512 x 512
        self.jacobian = jacobian
        self.offset = np.zeros(2)
        self.left = frames

    def running(self) -> bool:
        self.left -= 1
        return self.left >= 0

    def read(self) -> np.ndarray:
        tx, ty = self.offset - (56.0, 66.0)
        m = np.array([[1.0, 0.0, tx], [0.0, 1.0, ty]])
        return cv2.warpAffine(self.photo, m, (400, 380), flags=cv2.INTER_LINEAR)

    def move_tendons(self, dq_mm: np.ndarray) -> np.ndarray:
        dq = np.clip(dq_mm, -0.05, 0.05)  # the robot's own limits
        self.offset += GAIN * rotate(self.jacobian @ dq, PSI_RAD)
        return dq


def _readme_example() -> str:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Add the orientation correction to your own robot loop", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_own_loop_example_learns_the_roll():
    jac = np.array([[250.0, 0.0, -250.0, 0.0], [0.0, 250.0, 0.0, -250.0]])
    rig = _SyntheticRig(jac, frames=90)
    k = [0]

    def my_image_command() -> np.ndarray:
        k[0] += 1  # 3 px per frame, turning once in 90 frames: the view stays on the photo
        a = 2 * math.pi * k[0] / 90
        return 3.0 * np.array([math.cos(a), math.sin(a)])

    namespace = {
        "robot": rig,
        "camera": rig,
        "my_jacobian": lambda: jac,
        "my_image_command": my_image_command,
    }
    exec(compile(_readme_example(), str(README), "exec"), namespace)
    est = namespace["est"]
    assert rig.left < 0  # the loop ran every frame
    assert abs(float(wrap_angle(est.theta_hat_rad + PSI_RAD))) < math.radians(5.0)
