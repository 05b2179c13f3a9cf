"""Each member of a K-critic model alone, then the model as trained (their mean ψ), on the run's
own unseen-object test episodes (reset seeds run seed + 2, ...), one csv row each with the wins
per episode.

python docs/data/session34/ens_members.py OUT.csv RUN_SEED EPISODES MODEL
"""

import csv
import importlib.util
import sys
from pathlib import Path

from sb3_q2opt import Q2Opt
from sb3_q2opt.ensemble import member

spec = importlib.util.spec_from_file_location(
    "se", "docs/data/session33/ensembles/seed_ensemble.py"
)
se = importlib.util.module_from_spec(spec)
spec.loader.exec_module(se)


def member_model(path: Path, k: int):
    """The model at ``path`` acting with its member ``k`` alone (θ̄1 or θ, as it acts)."""
    model = Q2Opt.load(path, device="cpu")
    model.policy.set_acting_critic(member(model.policy.acting_critic, k))
    return model


if __name__ == "__main__":
    out, run_seed, episodes, path = (
        Path(sys.argv[1]),
        int(sys.argv[2]),
        int(sys.argv[3]),
        Path(sys.argv[4]),
    )
    env = se.test_env()
    done = {r["model"] for r in csv.DictReader(open(out))} if out.is_file() else set()
    n = Q2Opt.load(path, device="cpu").policy.n_critics
    for k in range(n):
        if f"member{k}" not in done:
            se.scored_row(
                out, "model", f"member{k}", member_model(path, k), env, episodes, run_seed + 2
            )
    if "ensemble" not in done:
        model = Q2Opt.load(path, device="cpu")
        se.scored_row(out, "model", "ensemble", model, env, episodes, run_seed + 2)
