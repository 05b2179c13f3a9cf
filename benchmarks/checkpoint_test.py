"""Test success against env steps: every saved checkpoint of one training run scored on the run's
own unseen-object test episodes (``learn_bingrasp.py``'s: reset seeds run seed + 2, ...).

``learn_bingrasp.py --checkpoint-freq N`` keeps the model every N env steps
(``<out>/<variant>/checkpoints/rl_model_<N>_steps.zip``), but its curve is the 20-episode
evaluations on *train* objects, which swing by ±0.2 (docs/results.md 1a). This scores each
checkpoint on the 100 test episodes that the run's final model is scored on, so that one long run
says whether more env steps still help, with a standard error of ~0.05 per point:

    python benchmarks/checkpoint_test.py runs/repro/train/q2f/seed0/q2f --seed 0
    # beside a run still training: score each checkpoint as it appears, until model.zip is there
    python benchmarks/checkpoint_test.py runs/repro/train/q2f/seed0/q2f --seed 0 --watch 60

One row per checkpoint in ``<run>/checkpoint_test.csv`` (``--csv``), appended as each is scored;
rows already there are skipped, so the command resumes. ``model.zip`` (the final model) is the
row ``final``. ``--plot PNG`` draws the rows (with a binomial standard-error band) beside the
run's 20-episode train-object evaluations (its ``eval.csv``), from the csvs alone:

    python benchmarks/checkpoint_test.py runs/.../q2f --seed 0 --plot-only --plot curve.png

``--average FROM`` also scores one more network: the mean of the weights (θ, θ̄1 and θ̄2 alike)
of every checkpoint from FROM env steps on, the row ``average_<first>-<last>`` (the env steps
of the first and last checkpoint it takes in). This is stochastic weight averaging (Izmailov et
al. 2018, "Averaging Weights Leads to Wider Optima and Better Generalization", which averages
SGD's iterates along one run's plateau) applied to the critic a CEM policy acts with: a probe of
whether the checkpoints' swings are noise around one good critic (docs/results.md 1y):

    python benchmarks/checkpoint_test.py runs/repro/train/q2f/seed1/q2f --seed 1 --average 10000

``--ensemble FROM`` scores the same checkpoints as one policy the other way round: each keeps
its own weights, and CEM maximises the mean of their scores ψ (QT-Opt: the mean success
probability), the row ``ensemble_<first>-<last>``. A snapshot ensemble (Huang et al. 2017,
"Snapshot Ensembles: Train 1, Get M for Free") at acting time only: it averages the critics'
judgements rather than their weights, so it does not need them to lie in one basin.
``--every STEPS`` takes only the checkpoints at multiples of STEPS (the row
``ensemble_<first>-<last>_every<STEPS>``): what a run saving every STEPS env steps would have
kept, from a run that saved more often (docs/results.md 1ad):

    python benchmarks/checkpoint_test.py runs/repro/train/q2r/seed0/q2r --seed 0 \
        --ensemble 10000 --every 10000
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

FIELDS = (
    "checkpoint",
    "env_steps",
    "episodes",
    "test_success",
    "mean_length",
    "empty_close",
    "regrasp",
    "high_force_contacts",
    "wall_s",
)


def checkpoints(run: Path) -> list[tuple[str, int | None, Path]]:
    """(label, env steps, path) of the run's saved models, in order of env steps; the final
    ``model.zip`` last, as ``final`` (its env steps are the run's, not in its name)."""
    from sb3_q2opt.ensemble import checkpoint_files

    found = checkpoint_files(run / "checkpoints")
    out: list[tuple[str, int | None, Path]] = [(str(n), n, p) for n, p in found]
    if (run / "model.zip").is_file():
        out.append(("final", None, run / "model.zip"))
    return out


def scored(csv_path: Path) -> set[str]:
    """The checkpoint labels that already have a row."""
    if not csv_path.is_file():
        return set()
    with csv_path.open(newline="") as f:
        return {row["checkpoint"] for row in csv.DictReader(f)}


def append_row(csv_path: Path, row: dict) -> None:
    new = not csv_path.is_file()
    with csv_path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def averaged_model(paths: list[Path]):
    """The model saved at ``paths[0]`` with every parameter of its policy (the critic θ and its
    targets θ̄1, θ̄2) replaced by that parameter's mean over all ``paths``: torch's
    ``AveragedModel`` (its default, the equal-weight running mean of SWA), fed the checkpoints
    in turn.

    :raises ValueError: fewer than two paths, or models whose networks differ
    """
    from torch.optim.swa_utils import AveragedModel

    from sb3_q2opt import Q2Opt

    if len(paths) < 2:
        raise ValueError(f"a weight average needs at least two checkpoints, got {len(paths)}")
    model = Q2Opt.load(paths[0], device="cpu")
    shapes = {k: tuple(v.shape) for k, v in model.policy.state_dict().items()}
    average = AveragedModel(model.policy, device="cpu")
    average.update_parameters(model.policy)
    for path in paths[1:]:
        policy = Q2Opt.load(path, device="cpu").policy
        theirs = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
        if theirs != shapes:
            key = next(k for k in {**shapes, **theirs} if shapes.get(k) != theirs.get(k))
            raise ValueError(
                f"{path} has another network than {paths[0]} ({key}: "
                f"{theirs.get(key)} against {shapes.get(key)})"
            )
        average.update_parameters(policy)
    model.policy.load_state_dict(average.module.state_dict())
    return model


def ensemble_model(paths: list[Path]):
    """The model saved at ``paths[-1]`` acting on the mean ψ of every path's critic (θ̄1 or θ,
    as the run acts): :func:`sb3_q2opt.ensemble.ensemble_of`, the model ``q2opt ensemble``
    saves. Scored here only; it is not trained further.

    :raises ValueError: fewer than two paths, or models that cannot join one ensemble
    """
    from sb3_q2opt.ensemble import ensemble_of

    return ensemble_of(paths, device="cpu")


def score(path_or_model, env, episodes: int, seed: int) -> dict:
    """One model (a saved path, or a loaded one) on ``episodes`` test episodes from reset seed
    ``seed``."""
    from q2opt.evaluation import evaluate, regrasp_after_empty_close, success_rate
    from sb3_q2opt import Q2Opt

    start = time.time()
    if isinstance(path_or_model, str | Path):
        model = Q2Opt.load(path_or_model, device="cpu")
    else:
        model = path_or_model
    eps = evaluate(model, env, episodes, seed)
    empty, regrasp = regrasp_after_empty_close(eps)
    contacts = [int(ep.infos[-1].get("high_force_contacts", 0)) for ep in eps]
    return {
        "episodes": len(eps),
        "test_success": success_rate(eps),
        "mean_length": float(np.mean([len(ep) for ep in eps])),
        "empty_close": empty,
        "regrasp": regrasp,
        "high_force_contacts": float(np.mean(contacts)),
        "wall_s": round(time.time() - start, 1),
    }


def plot(csv_path: Path, png_path: Path, eval_csv: Path | None, title: str) -> None:
    """Test success per checkpoint (± its binomial standard error) and, when ``eval_csv`` is
    there, the run's train-object evaluations, against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with csv_path.open(newline="") as f:
        every = list(csv.DictReader(f))
    rows = sorted((r for r in every if r["env_steps"]), key=lambda r: int(r["env_steps"]))
    xs = np.array([int(r["env_steps"]) for r in rows])
    ps = np.array([float(r["test_success"]) for r in rows])
    se = np.sqrt(ps * (1 - ps) / np.array([int(r["episodes"]) for r in rows]))
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
    n = rows[0]["episodes"] if rows else "?"
    ax.plot(xs, ps, marker="o", label=f"checkpoint, {n} unseen-object test episodes")
    ax.fill_between(xs, ps - se, ps + se, alpha=0.2, label="± binomial standard error")
    if eval_csv is not None and eval_csv.is_file():
        with eval_csv.open(newline="") as f:
            ev = list(csv.DictReader(f))
        ax.plot(
            [int(r["timesteps"]) for r in ev],
            [float(r["success_rate"]) for r in ev],
            ls=":",
            marker=".",
            color="gray",
            label="evaluations, 20 train-object episodes",
        )
    for (kind, first, last), value in combined_rows(every).items():
        ls, color, what = _COMBINED_STYLE[kind]
        ax.plot([first, last], [value, value], ls=ls, lw=2.5, color=color, alpha=0.8)
        ax.annotate(
            f"{what} {first // 1000}k–{last // 1000}k: {value:.2f}",
            (last, value),
            xytext=(-4, 4),
            textcoords="offset points",
            ha="right",
            fontsize=7,
            color=color,
        )
    ax.set_xlabel("environment steps")
    ax.set_ylabel("grasp success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


#: how the plot draws a combined row: line style, colour, name
_COMBINED_STYLE = {
    "average": ("--", "tab:green", "weight average"),
    "ensemble": ("-", "tab:red", "ensemble (mean ψ)"),
}


def combined_rows(rows: list[dict]) -> dict[tuple[str, int, int], float]:
    """The ``average_A-B`` / ``ensemble_A-B`` rows' test success by (kind, A, B)."""
    found = {}
    for row in rows:
        kind, _, span = row["checkpoint"].partition("_")
        first, _, last = span.partition("-")
        if kind in ("average", "ensemble") and first.isdigit() and last.isdigit():
            found[kind, int(first), int(last)] = float(row["test_success"])
    return found


def score_combined(kind: str, start: int, args: argparse.Namespace, env, csv_path: Path) -> int:
    """Score the weight average (``kind="average"``) or the ensemble (``"ensemble"``) of the
    run's checkpoints from env step ``start`` on as one more row, unless it has one; 0, or 2
    with one line on stderr when there is nothing to combine."""
    every = args.every or 1
    later = [(n, p) for _, n, p in checkpoints(args.run) if n is not None and n >= start]
    later = [(n, p) for n, p in later if n % every == 0]
    if len(later) < 2:
        print(
            f"--{kind} {start}: {len(later)} checkpoint(s) from there on, "
            "at least two are needed; nothing combined",
            file=sys.stderr,
        )
        return 2
    label = f"{kind}_{later[0][0]}-{later[-1][0]}" + (f"_every{every}" if args.every else "")
    if label in scored(csv_path):
        return 0
    build = averaged_model if kind == "average" else ensemble_model
    try:
        model = build([p for _, p in later])
    except ValueError as err:
        print(f"--{kind}: {err}", file=sys.stderr)
        return 2
    row = {"checkpoint": label, "env_steps": ""}
    row.update(score(model, env, args.episodes, args.seed + 2))
    append_row(csv_path, row)
    what = "weights" if kind == "average" else "scores ψ"
    print(
        f"{label}: the mean of {len(later)} checkpoints' {what}, test success "
        f"{row['test_success']:.2f}, {row['mean_length']:.1f} steps ({row['wall_s']:.0f} s)",
        flush=True,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="learn_bingrasp.py's <out>/<variant> folder")
    parser.add_argument("--seed", type=int, required=True, help="the run's seed (tests: seed + 2)")
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--obs-mode", default="rgb_wrist_proprio", help="the run's (the recipe's)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--csv", type=Path, help="default <run>/checkpoint_test.csv")
    parser.add_argument(
        "--watch",
        type=float,
        metavar="SECONDS",
        help="keep looking for new checkpoints every SECONDS until model.zip is scored",
    )
    parser.add_argument(
        "--average",
        type=int,
        metavar="FROM",
        help="also score the weight average of the checkpoints from FROM env steps on",
    )
    parser.add_argument(
        "--ensemble",
        type=int,
        metavar="FROM",
        help="also score the ensemble (mean ψ) of the checkpoints from FROM env steps on",
    )
    parser.add_argument(
        "--every",
        type=int,
        metavar="STEPS",
        help="with --average / --ensemble: only the checkpoints at multiples of STEPS env steps "
        "(what a run saving every STEPS would have kept); the row gets _every<STEPS>",
    )
    parser.add_argument("--plot", type=Path, metavar="PNG", help="draw the csv's rows into PNG")
    parser.add_argument("--title", help="the plot's title (default: the run folder and seed)")
    parser.add_argument(
        "--plot-only", action="store_true", help="with --plot: score nothing, only draw the csv"
    )
    args = parser.parse_args(argv)
    csv_path = args.csv or args.run / "checkpoint_test.csv"
    title = args.title or f"{args.run}, seed {args.seed}"
    if args.plot_only:
        if args.plot is None:
            parser.error("--plot-only needs --plot PNG")
        if not csv_path.is_file():
            parser.error(f"no such csv: {csv_path}")
        plot(csv_path, args.plot, args.run / "eval.csv", title)
        return 0
    if not args.run.is_dir():
        parser.error(f"no such run folder: {args.run}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.every is not None and args.every < 1:
        parser.error(f"--every must be >= 1 env steps, got {args.every}")
    if args.every is not None and args.average is None and args.ensemble is None:
        parser.error("--every needs --average FROM or --ensemble FROM")
    for flag in ("average", "ensemble"):
        if getattr(args, flag) is not None and getattr(args, flag) < 0:
            parser.error(f"--{flag} must be >= 0 env steps, got {getattr(args, flag)}")
    if not checkpoints(args.run) and args.watch is None:
        parser.error(
            f"{args.run} has no checkpoints/rl_model_<N>_steps.zip and no model.zip "
            "(learn_bingrasp.py --checkpoint-freq N saves them; --watch waits for them)"
        )
    import gymnasium as gym
    import torch

    import grasp_gym  # noqa: F401 - registers BinGrasp

    torch.set_num_threads(1)
    env = gym.make(
        args.env, image_size=args.image_size, object_split="test", obs_mode=args.obs_mode
    )
    print(
        f"{args.run}: {args.episodes} test episodes from reset seed {args.seed + 2} per "
        f"checkpoint, into {csv_path}",
        flush=True,
    )
    try:
        while True:
            done = scored(csv_path)
            for label, steps, path in checkpoints(args.run):
                if label in done:
                    continue
                row = {"checkpoint": label, "env_steps": "" if steps is None else steps}
                row.update(score(path, env, args.episodes, args.seed + 2))
                append_row(csv_path, row)
                print(
                    f"{label:>7}: test success {row['test_success']:.2f}, "
                    f"{row['mean_length']:.1f} steps, {row['high_force_contacts']:.2f} "
                    f"high-force contacts/episode ({row['wall_s']:.0f} s)",
                    flush=True,
                )
            if args.watch is None or "final" in scored(csv_path):
                break
            time.sleep(args.watch)
        for kind, start in (("average", args.average), ("ensemble", args.ensemble)):
            if start is not None and (rc := score_combined(kind, start, args, env, csv_path)):
                return rc
    except KeyboardInterrupt:
        print("stopped; the rows so far are kept, and the same command resumes", file=sys.stderr)
        return 130
    finally:
        env.close()
    if args.plot is not None:
        plot(csv_path, args.plot, args.run / "eval.csv", title)
    return 0


if __name__ == "__main__":
    sys.exit(main())
