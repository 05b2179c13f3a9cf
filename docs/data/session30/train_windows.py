"""Training success over env-step windows, as results.md's tables give it: the mean of the
logged last-100-episode success (``rollout/success_rate``) over the progress rows whose env step
lies in the window (1-4k and 7-10k).

    python docs/data/session30/train_windows.py RUN/q2f/logs/progress.csv ...
"""

import csv
import sys

import numpy as np


def window_success(path: str, lo: float, hi: float) -> float:
    with open(path) as fh:
        rows = [
            r
            for r in csv.DictReader(fh)
            if r.get("time/total_timesteps") and r.get("rollout/success_rate")
        ]
    steps = np.array([float(r["time/total_timesteps"]) for r in rows])
    success = np.array([float(r["rollout/success_rate"]) for r in rows])
    inside = (steps >= lo) & (steps <= hi)
    return float(success[inside].mean())


if __name__ == "__main__":
    for path in sys.argv[1:]:
        early, late = window_success(path, 1000, 4000), window_success(path, 7000, 10000)
        print(f"{path}: {early:.3f} over 1-4k, {late:.3f} over 7-10k")
