"""results.md 1ac: the saved snapshot ensemble (q2opt ensemble) against 1ab's acting-time
ensemble of the same checkpoints: the largest difference of their deterministic actions over
5 steps of 10 test episodes.

python docs/data/session35/same_actions.py runs/s35/q2r_s0_ens.zip
"""

import sys

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from sb3_q2opt import Q2Opt
from sb3_q2opt.ensemble import CriticEnsemble, checkpoint_files

RUN = "runs/repro/train/q2r/seed0/q2r/checkpoints"
paths = [p for _, p in checkpoint_files(RUN, 10000)]
models = [Q2Opt.load(p, device="cpu") for p in paths]
old = models[-1]
old.policy.set_acting_critic(CriticEnsemble([m.policy.acting_critic for m in models]))
new = Q2Opt.load(sys.argv[1], device="cpu")
env = gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")
diff = 0.0
for seed in range(10):
    obs, _ = env.reset(seed=seed)
    for _ in range(5):
        a = old.predict(obs, deterministic=True)[0]
        b = new.predict(obs, deterministic=True)[0]
        diff = max(diff, float(np.abs(a - b).max()))
        obs, *_ = env.step(a)
print("max diff", diff)
