"""Roll out a trained Q2Opt model on BinGrasp-v0 and print what its critic thinks at every step.

Usage::

    python examples/inspect_policy.py runs/q2opt-main/model.zip --episodes 3 --object-split test

For each step it prints the gripper's height above the bin floor and whether it is closed, the
action the policy takes, the critic's score ψ of that action, and the scores of three
alternatives in the same state: terminate now (the gripper as it is), close the gripper and
continue, close and terminate in one step. ``Q2OptPolicy.score_actions`` computes the scores with
the deterministic policy's own quantile levels, so the chosen action's score is the one CEM found.
This is how a policy that stops at once, never closes or never stops shows itself.

The env settings (image size, observation mode) are read from the model; pass ``--stochastic``
to watch the sampled policy instead of the deterministic one.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import grasp_gym  # noqa: F401 - registers BinGrasp-v0
from grasp_gym.envs.scene import BIN_FLOOR_Z
from sb3_q2opt import Q2Opt

#: the columns of the scores: the chosen action, terminate now, close, close and terminate
SCORE_COLUMNS = "   psi   term  close    c+t"


def env_kwargs_of(model: Q2Opt) -> dict:
    """BinGrasp settings that match the model's observation space."""
    space = model.observation_space
    if isinstance(space, spaces.Dict):
        return {"obs_mode": "rgb_proprio", "image_size": int(space["image"].shape[1])}
    return {"obs_mode": "rgb", "image_size": int(space.shape[1])}


def alternatives(action: np.ndarray) -> np.ndarray:
    """The chosen action and three variants of it: terminate, close, close + terminate."""
    term, close, both = action.copy(), action.copy(), action.copy()
    term[5] = 1.0
    close[4], close[5] = 1.0, -1.0
    both[4], both[5] = 1.0, 1.0
    return np.stack([action, term, close, both])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="a Q2Opt .zip trained on BinGrasp-v0")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--object-split", choices=("train", "test"), default="train")
    parser.add_argument("--seed", type=int, default=100, help="reset seed of the first episode")
    parser.add_argument("--stochastic", action="store_true", help="sample instead of argmax")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    model = Q2Opt.load(args.model, device="cpu")
    env = gym.make("BinGrasp-v0", object_split=args.object_split, **env_kwargs_of(model))
    base = env.unwrapped
    successes = []
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        print(f"episode {episode} (reset seed {args.seed + episode})")
        print(f"  {'step':>4}  {'height':>6} {'closed':>6}   {'action':<31}  {SCORE_COLUMNS}")
        done, step = False, 0
        while not done:
            action, _ = model.predict(obs, deterministic=not args.stochastic)
            scores = model.policy.score_actions(obs, alternatives(np.asarray(action)))
            height = float(base.robot.tcp()[2]) - BIN_FLOOR_Z
            shown = " ".join(f"{x:+.1f}" for x in action)
            print(
                f"  {step:4d}  {height:6.3f} {int(base.robot.closed):6d}   [{shown}]  "
                + " ".join(f"{s:6.3f}" for s in scores)
            )
            obs, reward, done, _, info = env.step(action)
            step += 1
        successes.append(bool(info["is_success"]))
        print(f"  -> {'success' if successes[-1] else 'failure'} after {step} steps")
    print(f"success rate {np.mean(successes):.2f} over {args.episodes} episodes")
    env.close()


if __name__ == "__main__":
    main()
