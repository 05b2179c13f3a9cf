"""Ensembles of subsets of the five cip seeds on reset seed 2's 100 episodes.

python docs/data/session33/ensembles/subset_ensembles.py
"""

import importlib.util
from pathlib import Path

spec = importlib.util.spec_from_file_location("se", Path(__file__).with_name("seed_ensemble.py"))
se = importlib.util.module_from_spec(spec)
spec.loader.exec_module(se)

P = ["runs/s31/cip_s0", "runs/s30/cip_s1", "runs/s31/cip_s2", "runs/s31/cip_s3", "runs/s31/cip_s4"]
out = Path("runs/s33/subset_ensembles.csv")
env = se.test_env()
for combo in [(0, 1), (2, 3), (1, 4), (0, 2, 4), (1, 2, 3)]:
    model = se.ct.ensemble_model([Path(P[i]) / "q2f/model.zip" for i in combo])
    se.scored_row(out, "members", "+".join(map(str, combo)), model, env, 100, 2)
