"""Session 29: the recipe's 64 px warm start recorded fresh (run from the repository root)."""

import time

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.recipe import env_recipe

if __name__ == "__main__":
    ws = env_recipe("BinGrasp-v1").warm_start
    kw = {"obs_mode": "rgb_wrist_proprio", "image_size": 64}
    did = ws.dataset_id("BinGrasp-v1", kw)
    print(did, flush=True)
    t = time.time()
    d = ws.record("BinGrasp-v1", kw, did, workers=2, data_path="runs/repro10k/datasets")
    print(d.total_episodes, d.total_steps, round(time.time() - t), "s", flush=True)
