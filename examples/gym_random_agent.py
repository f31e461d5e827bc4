"""A random policy on ContinuumServo-v0: its returns, the baseline the servo must beat.

python examples/gym_random_agent.py --episodes 3 --seconds 15
"""

from __future__ import annotations

import argparse

import gymnasium

import continuum_servo.gym  # noqa: F401  (registers ContinuumServo-v0)
from continuum_servo.gym.policies import RandomPolicy, run_episode


def main(argv: list[str] | None = None) -> list[float]:
    """Run the episodes, print each return, and return them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="one-bend")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--action", default="image", choices=["image", "tendons"])
    args = parser.parse_args(argv)
    env = gymnasium.make(
        "ContinuumServo-v0", env=args.env, action=args.action, seconds=args.seconds
    )
    policy = RandomPolicy(env, seed=0)
    returns = []
    for episode in range(args.episodes):
        result = run_episode(env, policy, seed=episode)
        returns.append(result["return"])
        print(
            f"random episode {episode}: return {result['return']:.1f} over "
            f"{result['steps']:.0f} steps, final distance {result['final_distance_px']:.0f} px"
        )
    env.close()
    return returns


if __name__ == "__main__":
    main()
