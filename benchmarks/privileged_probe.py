"""How much could a perfect view of the close tell?  Privileged features of the scripted close.

Runs the scripted policy and, at the step where it closes the gripper, reads what the simulator
knows: the horizontal distance from the tool centre point to the nearest object's centre, and
how many objects lie within 2 cm of it. Prints the ROC AUC of each for the episode's success
(the same score ``critic_probe.py`` gives the critic's ψ at the close). If these separate
successes from failures far better than the critic's 0.59, the information exists in the world
and the question is the view and the trunk; if not, the scripted close is close to a coin flip
whatever one sees.

    python benchmarks/privileged_probe.py --episodes 300
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401 - registers BinGrasp
from sb3_q2opt.protocol import make_named_policy

sys.path.insert(0, str(Path(__file__).parent))
from critic_probe import roc_auc  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    env = gym.make("BinGrasp-v1", image_size=args.image_size, obs_mode="rgb_proprio")
    base = env.unwrapped
    policy = make_named_policy(env, "scripted", args.seed)
    distance, near, success = [], [], []
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=args.seed * 100_000 + ep)
        state, start, done, closed_at = None, True, False, None
        while not done:
            action, state = policy.predict(
                obs, state=state, episode_start=np.array([start]), deterministic=False
            )
            action = np.asarray(action).reshape(-1)
            start = False
            if closed_at is None and action[4] > 0:  # the close: what the world looks like now
                tcp = base.robot.tcp()
                centres = np.array([base.sim.base_pose(n)[0] for n in base.object_names])
                d = np.linalg.norm(centres[:, :2] - tcp[:2], axis=1)
                closed_at = (float(d.min()), int((d < 0.02).sum()))
            obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        if closed_at is not None:
            distance.append(closed_at[0])
            near.append(closed_at[1])
            success.append(bool(info.get("is_success", False)))
    env.close()
    distance, near, success = np.array(distance), np.array(near), np.array(success)
    print(f"{len(success)} scripted episodes with a close, success {success.mean():.2f}")
    print(
        f"nearest object centre at the close: {np.median(distance[success]) * 100:.1f} cm "
        f"(successes) vs {np.median(distance[~success]) * 100:.1f} cm (failures), median"
    )
    print(f"AUC of −distance: {roc_auc(-distance[success], -distance[~success]):.3f}")
    print(f"AUC of objects within 2 cm: {roc_auc(near[success], near[~success]):.3f}")


if __name__ == "__main__":
    main()
