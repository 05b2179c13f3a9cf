"""Ensembles of subsets of the five cip seeds on reset seed 2's 100 episodes."""

import csv
import importlib.util
import time
from pathlib import Path

import gymnasium as gym
import torch

import grasp_gym  # noqa: F401
from q2opt.evaluation import evaluate, success_rate

torch.set_num_threads(1)
spec = importlib.util.spec_from_file_location("ct", "benchmarks/checkpoint_test.py")
ct = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ct)
P = ["runs/s31/cip_s0", "runs/s30/cip_s1", "runs/s31/cip_s2", "runs/s31/cip_s3", "runs/s31/cip_s4"]
out = Path("runs/s33/subset_ensembles.csv")
env = gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")
for combo in [(0, 1), (2, 3), (1, 4), (0, 2, 4), (1, 2, 3)]:
    t = time.time()
    model = ct.ensemble_model([Path(P[i]) / "q2f/model.zip" for i in combo])
    eps = evaluate(model, env, 100, 2)
    r = {"members": "+".join(map(str, combo)), "success": success_rate(eps)}
    r["wins"] = "".join("1" if e.success else "0" for e in eps)
    r["wall_s"] = round(time.time() - t, 1)
    new = not out.is_file()
    with open(out, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(r))
        if new:
            writer.writeheader()
        writer.writerow(r)
    print(r["members"], r["success"], r["wall_s"], flush=True)
