"""ContinuumServo-v0: the Gymnasium API contract, the spec, and the servo beating random."""

import runpy
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import continuum_servo.gym  # noqa: F401
from continuum_servo.gym.policies import RandomPolicy, ServoPolicy, run_episode

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize(("observation", "action"), [("features", "image"), ("image", "tendons")])
def test_check_env_passes(observation, action):
    env = gymnasium.make(
        "ContinuumServo-v0", env="no-bend", observation=observation, action=action, seconds=0.5
    )
    check_env(env.unwrapped, skip_render_check=True)


def test_spec_seeded_reset_limits_truncation_and_ground_truth():
    env = gymnasium.make("ContinuumServo-v0", env="one-bend", action="tendons", seconds=0.5)
    base = env.unwrapped
    obs1, info1 = env.reset(seed=3)
    obs2, info2 = env.reset(seed=3)
    assert np.array_equal(obs1, obs2) and obs1.shape == (9,)
    assert np.array_equal(info1["true_target_px"], info2["true_target_px"])
    # The environment's truth: one-bend's roll (docs/simulator.md: 60 + 20/90 * 90 deg).
    assert info1["true_roll_deg"] == pytest.approx(80.0)
    assert obs1[2] == 1.0 and np.hypot(*(obs1[:2] - info1["true_target_px"])) < 1.5
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        _, reward, terminated, truncated, info = env.step(np.full(4, 10.0))  # far past limits
        steps += 1
        assert np.all(np.abs(base._q) <= base.config.q_limit_mm + 1e-12)
        assert reward == pytest.approx(-info["distance_px"] / base._d0)
    assert truncated and not terminated and steps == 15  # 0.5 s at 30 fps
    max_step = base.config.rate_limit_mm_s * base.config.dt_s
    assert env.action_space.high == pytest.approx(np.full(4, max_step))


def test_servo_policy_beats_random_and_terminates_with_the_bonus():
    env = gymnasium.make("ContinuumServo-v0", env="no-bend", action="tendons", seconds=4.5)
    servo = run_episode(env, ServoPolicy(env), seed=0)
    rand = run_episode(env, RandomPolicy(env, seed=0), seed=0)
    assert servo["terminated"] == 1.0 and servo["final_distance_px"] <= 10.0
    assert rand["terminated"] == 0.0
    assert servo["return"] > rand["return"]


def test_examples_print_their_returns(capsys):
    runpy.run_path(str(EXAMPLES / "gym_random_agent.py"), run_name="example")["main"](
        ["--env", "no-bend", "--episodes", "1", "--seconds", "0.5"]
    )
    assert "random episode 0: return" in capsys.readouterr().out
    returns = runpy.run_path(str(EXAMPLES / "gym_servo_policy.py"), run_name="example")["main"](
        ["--env", "no-bend", "--episodes", "1", "--seconds", "0.5"]
    )
    assert set(returns) == {"servo", "random"} and "mean return" in capsys.readouterr().out


def test_faults_reach_the_environment_and_info_says_why_a_frame_was_held():
    env = gymnasium.make("ContinuumServo-v0", env="no-bend", faults="blank=0.1-0.2", seconds=0.3)
    env.reset(seed=0)
    reasons = []
    for _ in range(8):
        obs, *_, info = env.step(np.zeros(2, dtype=np.float32))
        reasons.append(info["reason"])
        if info["reason"] != "ok":
            assert obs[2] == 0.0 and obs[5] == 0.0  # no target, no flow from a held frame
    assert "ok" in reasons and any(r != "ok" for r in reasons)
