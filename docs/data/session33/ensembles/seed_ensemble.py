"""Members and their ensemble (checkpoint_test.ensemble_model) on the same test episodes.

python docs/data/session33/ensembles/seed_ensemble.py OUT.csv RESET_SEED EPISODES MODEL...
"""

import csv
import importlib.util
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

import grasp_gym  # noqa: F401
from q2opt.evaluation import evaluate, success_rate
from sb3_q2opt import Q2Opt

torch.set_num_threads(1)
spec = importlib.util.spec_from_file_location("ct", "benchmarks/checkpoint_test.py")
ct = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ct)
out, seed, episodes = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
paths = [Path(p) for p in sys.argv[4:]]
env = gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")
done = {r["model"] for r in csv.DictReader(open(out))} if out.is_file() else set()


def row(name, model):
    t = time.time()
    eps = evaluate(model, env, episodes, seed)
    wins = "".join("1" if ep.success else "0" for ep in eps)
    r = {"model": name, "success": success_rate(eps), "wins": wins}
    r["wall_s"] = round(time.time() - t, 1)
    new = not out.is_file()
    with open(out, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(r))
        if new:
            writer.writeheader()
        writer.writerow(r)
    print(name, r["success"], r["wall_s"], flush=True)


for p in paths:
    if str(p) not in done:
        row(str(p), Q2Opt.load(p, device="cpu"))
if "ensemble" not in done:
    row("ensemble", ct.ensemble_model(paths))
