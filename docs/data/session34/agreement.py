"""How alike the members of an ensemble succeed, episode by episode, from a csv of
``seed_ensemble.py`` or ``ens_members.py`` (rows: model, success, wins).

For each csv: each member's success, the share of episodes won by at least one member, and the
phi coefficient (Pearson's r of two 0/1 series) between every pair of members' wins.

python docs/data/session34/agreement.py CSV...
"""

import csv
import itertools
import sys

import numpy as np


def agreement(path: str) -> dict:
    rows = [r for r in csv.DictReader(open(path)) if r["model"] != "ensemble"]
    wins = np.array([[c == "1" for c in r["wins"]] for r in rows], dtype=float)
    phis = [
        np.corrcoef(wins[a], wins[b])[0, 1] for a, b in itertools.combinations(range(len(wins)), 2)
    ]
    return {
        "members": [round(float(w), 2) for w in wins.mean(axis=1)],
        "any_member_wins": round(float(wins.max(axis=0).mean()), 2),
        "phi_mean": round(float(np.mean(phis)), 3),
        "phi_range": (round(float(np.min(phis)), 2), round(float(np.max(phis)), 2)),
    }


if __name__ == "__main__":
    for path in sys.argv[1:]:
        print(path, agreement(path))
