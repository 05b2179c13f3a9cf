"""results.md 1ac: 1ab's ensemble row scored again through checkpoint_test.py's own path, with
one torch thread.

python docs/data/session35/thread_check.py
"""

import importlib.util

import gymnasium as gym
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from sb3_q2opt.ensemble import checkpoint_files

torch.set_num_threads(1)
spec = importlib.util.spec_from_file_location("ct", "benchmarks/checkpoint_test.py")
ct = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ct)
paths = [p for _, p in checkpoint_files("runs/repro/train/q2r/seed0/q2r/checkpoints", 10000)]
env = gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")
print(ct.score(ct.ensemble_model(paths), env, 100, 2), flush=True)
