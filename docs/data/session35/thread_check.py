"""1ab's ensemble row through checkpoint_test's own path, one torch thread, now."""
import importlib.util, sys, torch, gymnasium as gym, grasp_gym  # noqa
torch.set_num_threads(1)
spec = importlib.util.spec_from_file_location("ct", "benchmarks/checkpoint_test.py")
ct = importlib.util.module_from_spec(spec); spec.loader.exec_module(ct)
from sb3_q2opt.ensemble import checkpoint_files
paths = [p for _, p in checkpoint_files("runs/repro/train/q2r/seed0/q2r/checkpoints", 10000)]
env = gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")
print(ct.score(ct.ensemble_model(paths), env, 100, 2), flush=True)
