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

spec = importlib.util.spec_from_file_location("ct", "benchmarks/checkpoint_test.py")
ct = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ct)


def test_env():
    torch.set_num_threads(1)
    return gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")


def scored_row(out: Path, key: str, name: str, model, env, episodes: int, seed: int) -> None:
    """``model`` on ``episodes`` episodes from reset seed ``seed``: a csv row, wins per episode."""
    t = time.time()
    eps = evaluate(model, env, episodes, seed)
    row = {key: name, "success": success_rate(eps)}
    row["wins"] = "".join("1" if ep.success else "0" for ep in eps)
    row["wall_s"] = round(time.time() - t, 1)
    new = not out.is_file()
    with open(out, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
    print(name, row["success"], row["wall_s"], flush=True)


if __name__ == "__main__":
    out, seed, episodes = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    paths = [Path(p) for p in sys.argv[4:]]
    env = test_env()
    done = {r["model"] for r in csv.DictReader(open(out))} if out.is_file() else set()
    for p in paths:
        if str(p) not in done:
            scored_row(out, "model", str(p), Q2Opt.load(p, device="cpu"), env, episodes, seed)
    if "ensemble" not in done:
        scored_row(out, "model", "ensemble", ct.ensemble_model(paths), env, episodes, seed)
