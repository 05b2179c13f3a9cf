"""Which view of the scripted close shows whether it will hold?  Views compared, one classifier.

``close_probe.py`` found that no small CNN learns, from 1500 over-the-shoulder 64-px images of
the scripted close, anything that predicts on held-out episodes whether the close will hold
(held-out AUC ~0.5), while the simulator's own gripper-to-object distance does (AUC 0.95,
``privileged_probe.py``). This probe renders the *same* scripted closes from several views and
trains the same classifier on each, so the view is the only thing that changes:

- ``shoulder``: BinGrasp's fixed over-the-shoulder camera (what the agent sees);
- ``tight``: the same camera with a narrower field of view, framed on the bin floor;
- ``wrist``: a camera fixed to the gripper (an eye-in-hand view, as many real grasping arms
  have), behind and above the fingers, looking down between them; it turns with the yaw
  (BinGrasp's ``obs_mode="rgb_wrist_proprio"`` second image, :func:`wrist_camera`).

    python benchmarks/view_probe.py --episodes 2000 --views shoulder wrist

Records once into ``--cache`` (an ``.npz`` per view set), then about a minute per view.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

import grasp_gym  # noqa: F401 - registers BinGrasp
from grasp_gym.envs.bin_grasp import CAMERA, wrist_camera
from grasp_gym.policies import ScriptedGraspPolicy
from grasp_gym.sim import Camera

sys.path.insert(0, str(Path(__file__).parent))
from close_probe import fit_classifier  # noqa: E402

TIGHT = Camera(eye=CAMERA.eye, target=(0.0, 0.0, 0.02), fov=34.0)


def view(env, name: str, size: int) -> np.ndarray:
    base = env.unwrapped
    sim = base._require_sim()
    if name == "shoulder":
        camera = CAMERA
    elif name == "tight":
        camera = TIGHT
    elif name == "wrist":
        camera = wrist_camera(base.robot.tcp())
    else:
        raise ValueError(f"unknown view {name!r}; expected shoulder, tight or wrist")
    return sim.render(camera, size, cache=name != "wrist")


def record(episodes: int, views: list[str], size: int, seed: int) -> dict[str, np.ndarray]:
    env = gym.make("BinGrasp-v1", image_size=size, obs_mode="rgb_proprio")
    policy = ScriptedGraspPolicy(env, seed=seed)
    images: dict[str, list[np.ndarray]] = {v: [] for v in views}
    labels = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed * 100_000 + ep)
        state, start, shot = None, True, None
        while True:
            action, state = policy.predict(obs, state, np.array([start]))
            start = False
            if action[4] > 0 and action[5] < 0:  # the close, before it happens
                shot = {v: view(env, v, size) for v in views}
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        if shot is not None:
            for v in views:
                images[v].append(shot[v].transpose(2, 0, 1))
            labels.append(float(info.get("is_success", False)))
        if (ep + 1) % 250 == 0:
            print(f"recorded {ep + 1}/{episodes} episodes", flush=True)
    env.close()
    out = {v: np.stack(images[v]) for v in views}
    out["labels"] = np.asarray(labels, np.float32)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--views", nargs="+", default=["shoulder", "tight", "wrist"])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--trunk", default="nature", choices=("nature", "small"))
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", default="runs/probe_cache")
    p.add_argument("--save-examples", default=None, help="write a png of a few closes per view")
    args = p.parse_args()
    th.set_num_threads(1)
    name = f"views_{'_'.join(sorted(args.views))}_{args.image_size}px_{args.episodes}_s{args.seed}"
    path = Path(args.cache) / f"{name}.npz"
    if path.exists():
        data = dict(np.load(path))
    else:
        data = record(args.episodes, args.views, args.image_size, args.seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **data)
    y = data["labels"]
    print(f"{len(y)} scripted closes, success {y.mean():.2f}; trunk {args.trunk}", flush=True)
    if args.save_examples:
        from PIL import Image

        grid = np.concatenate(
            [np.concatenate(list(data[v][:8].transpose(0, 2, 3, 1)), axis=1) for v in args.views]
        )
        Image.fromarray(grid).resize((grid.shape[1] * 3, grid.shape[0] * 3)).save(
            args.save_examples
        )
    test = np.random.default_rng(args.seed).permutation(len(y))
    test, train = test[: len(y) // 4], test[len(y) // 4 :]  # the same split for every view
    for v in args.views:
        x = data[v]
        rows = fit_classifier(
            (x[train], y[train]), (x[test], y[test]), args.trunk, args.epochs, seed=args.seed
        )
        for epoch, _, tr, te in rows:
            print(f"{v:9s} epoch {epoch:3d} | train AUC {tr:.3f} | held-out {te:.3f}", flush=True)


if __name__ == "__main__":
    main()
