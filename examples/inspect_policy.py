"""Roll out a trained Q2Opt model on BinGrasp-v1 and print what its critic thinks at every step.

Usage::

    python examples/inspect_policy.py runs/q2opt-main/model.zip --episodes 3 --object-split test

For each step it prints the gripper's height above the bin floor, whether it is closed and its
measured finger closure (1: closed on nothing), the action the policy takes, the critic's score ψ
of that action, and the scores of three alternatives in the same state: terminate now (the
gripper as it is), close the gripper and continue, close and terminate in one step.
``Q2OptPolicy.score_actions`` computes the scores with the deterministic policy's own quantile
levels, so the chosen action's score is the one CEM found.
This is how a policy that stops at once, never closes or never stops shows itself.

The env settings (image size, observation mode) are read from the model, and so is the env id
where ``q2opt train`` saved it with the model; otherwise it is ``BinGrasp-v1``, or ``BinGrasp-v0``
for a model whose ``rgb_proprio`` state has the first release's 3 numbers (``--env`` overrides
it). Pass ``--stochastic`` to watch the sampled policy instead of the deterministic one.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import grasp_gym  # noqa: F401 - registers BinGrasp-v1 (and v0)
from grasp_gym.envs.scene import BIN_FLOOR_Z
from sb3_q2opt import Q2Opt

#: the columns of the scores: the chosen action, terminate now, close, close and terminate
SCORE_COLUMNS = "   psi   term  close    c+t"


def env_kwargs_of(model: Q2Opt) -> dict:
    """BinGrasp settings that match the model's observation space."""
    space = model.observation_space
    if isinstance(space, spaces.Dict):
        mode = "rgb_wrist_proprio" if "wrist" in space.spaces else "rgb_proprio"
        return {"obs_mode": mode, "image_size": int(space["image"].shape[1])}
    return {"obs_mode": "rgb", "image_size": int(space.shape[1])}


def env_id_of(model: Q2Opt) -> str:
    """The env id the model was trained on: what ``q2opt train`` saved with it, else BinGrasp-v1
    (BinGrasp-v0 for a 3-number ``rgb_proprio`` state, the first release's)."""
    saved = getattr(model, "q2opt_env", None) or {}  # q2opt.cli.ENV_INFO_KEY
    if saved.get("id"):
        return str(saved["id"])
    space = model.observation_space
    if isinstance(space, spaces.Dict) and space["state"].shape == (3,):
        return "BinGrasp-v0"
    return "BinGrasp-v1"


def alternatives(action: np.ndarray) -> np.ndarray:
    """The chosen action and three variants of it: terminate, close, close + terminate."""
    term, close, both = action.copy(), action.copy(), action.copy()
    term[5] = 1.0
    close[4], close[5] = 1.0, -1.0
    both[4], both[5] = 1.0, 1.0
    return np.stack([action, term, close, both])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="a Q2Opt .zip trained on BinGrasp")
    parser.add_argument("--env", default=None, help="env id (default: the model's, see above)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--object-split", choices=("train", "test"), default="train")
    parser.add_argument("--seed", type=int, default=100, help="reset seed of the first episode")
    parser.add_argument("--stochastic", action="store_true", help="sample instead of argmax")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    model = Q2Opt.load(args.model, device="cpu")
    env_id, env_kwargs = args.env or env_id_of(model), env_kwargs_of(model)
    print(f"env {env_id}, {env_kwargs}, {args.object_split} objects")
    env = gym.make(env_id, object_split=args.object_split, **env_kwargs)
    base = env.unwrapped
    successes = []
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        print(f"episode {episode} (reset seed {args.seed + episode})")
        print(
            f"  {'step':>4}  {'height':>6} {'closed':>6} {'closure':>7}   {'action':<31}  "
            f"{SCORE_COLUMNS}"
        )
        done, step = False, 0
        while not done:
            action, _ = model.predict(obs, deterministic=not args.stochastic)
            scores = model.policy.score_actions(obs, alternatives(np.asarray(action)))
            height = float(base.robot.tcp()[2]) - BIN_FLOOR_Z
            shown = " ".join(f"{x:+.1f}" for x in action)
            print(
                f"  {step:4d}  {height:6.3f} {int(base.robot.closed):6d} "
                f"{base.robot.finger_closure():7.2f}   [{shown}]  "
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
