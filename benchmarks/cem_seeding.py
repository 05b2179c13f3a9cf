"""Deterministic CEM seeded from the observation vs a fixed seed: one trained model, the same 100
test-object episodes (reset seeds 2..101, as ``learn_bingrasp.py``'s test), success and length.

    python benchmarks/cem_seeding.py MODEL.zip [MODEL.zip ...]
"""

import sys
from dataclasses import replace

import gymnasium as gym
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.evaluation import evaluate, success_rate
from sb3_q2opt import Q2Opt

torch.set_num_threads(1)
for path in sys.argv[1:]:
    model = Q2Opt.load(path, device="cpu")
    env = gym.make("BinGrasp-v1", image_size=64, obs_mode="rgb_proprio", object_split="test")
    for seeding in ("fixed", "observation"):
        model.policy.cem_config = replace(model.policy.cem_config, deterministic_seeding=seeding)
        eps = evaluate(model, env, 100, seed=2)
        print(path, seeding, success_rate(eps), sum(len(e) for e in eps) / len(eps), flush=True)
