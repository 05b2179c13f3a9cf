"""Training success / mean Q at each 1000 env steps, from learn_bingrasp runs' logs/progress.csv.

Usage: python docs/data/session39/curves.py RUN/VARIANT/logs/progress.csv ...
"""

import csv
import sys


def fmt(value: str | None) -> str:
    return f"{float(value):.2f}" if value not in ("", None) else "-"


for path in sys.argv[1:]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    seen, parts = set(), []
    for r in rows:
        t = r.get("time/total_timesteps")
        if not t or int(float(t)) // 1000 in seen:
            continue
        k = int(float(t)) // 1000
        seen.add(k)
        parts.append(f"{k}k:{fmt(r.get('rollout/success_rate'))}/{fmt(r.get('train/q_mean'))}")
    print(path, " ".join(parts))
