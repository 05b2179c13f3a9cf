"""Members and their ensemble (checkpoint_test.ensemble_model) on the same test episodes."""
import csv, importlib.util, sys, time
from pathlib import Path
import gymnasium as gym, torch
import grasp_gym  # noqa
from q2opt.evaluation import evaluate, success_rate
from sb3_q2opt import Q2Opt
torch.set_num_threads(1)
spec = importlib.util.spec_from_file_location("ct", "benchmarks/checkpoint_test.py")
ct = importlib.util.module_from_spec(spec); spec.loader.exec_module(ct)
out, seed, episodes, paths = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), [Path(p) for p in sys.argv[4:]]
env = gym.make("BinGrasp-v1", image_size=64, object_split="test", obs_mode="rgb_wrist_proprio")
done = set()
if out.is_file():
    done = {r["model"] for r in csv.DictReader(open(out))}
def row(name, model):
    t = time.time(); eps = evaluate(model, env, episodes, seed)
    wins = "".join("1" if ep.success else "0" for ep in eps)
    r = {"model": name, "success": success_rate(eps), "wins": wins, "wall_s": round(time.time() - t, 1)}
    new = not out.is_file()
    with open(out, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(r)); new and w.writeheader(); w.writerow(r)
    print(name, r["success"], r["wall_s"], flush=True)
for p in paths:
    if str(p) not in done:
        row(str(p), Q2Opt.load(p, device="cpu"))
if "ensemble" not in done:
    row("ensemble", ct.ensemble_model(paths))
