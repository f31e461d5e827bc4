"""The built-in visual servo as the policy of ContinuumServo-v0, against a random policy.

    python examples/gym_servo_policy.py --episodes 3 --seconds 15

Prints both policies' returns on the same seeds; the servo centres the target and ends
the episode early with the convergence bonus, the random policy does not.
"""

from __future__ import annotations

import argparse

import gymnasium

import continuum_servo.gym  # noqa: F401  (registers ContinuumServo-v0)
from continuum_servo.gym.policies import RandomPolicy, ServoPolicy, run_episode


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    """Run both policies on the same seeds; print and return their returns."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="one-bend")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--action", default="tendons", choices=["image", "tendons"])
    parser.add_argument("--alpha", type=float, default=0.95)
    args = parser.parse_args(argv)
    env = gymnasium.make(
        "ContinuumServo-v0", env=args.env, action=args.action, seconds=args.seconds
    )
    policies = {"servo": ServoPolicy(env, alpha=args.alpha), "random": RandomPolicy(env, seed=0)}
    returns: dict[str, list[float]] = {name: [] for name in policies}
    for episode in range(args.episodes):
        for name, policy in policies.items():
            result = run_episode(env, policy, seed=episode)
            returns[name].append(result["return"])
            print(
                f"{name:6s} episode {episode}: return {result['return']:8.1f}, "
                f"{result['steps']:.0f} steps, converged {bool(result['terminated'])}, "
                f"final distance {result['final_distance_px']:.0f} px"
            )
    mean = {name: sum(r) / len(r) for name, r in returns.items()}
    print(f"mean return: servo {mean['servo']:.1f}, random {mean['random']:.1f}")
    env.close()
    return returns


if __name__ == "__main__":
    main()
