"""Does it learn to grasp?  Train QT-Opt, Q2R-Opt and Q2F-Opt on BinGrasp within a CPU budget.

Each variant trains online on the *train* objects at 64x64 (scripted exploration first, then
epsilon-greedy CEM, as in the paper's simulation setup) for ``--timesteps`` environment steps, is
evaluated every ``--eval-freq`` steps, and at the end is scored on unseen *test* objects with
deterministic CEM. The scripted exploration policy, scored on the same test episodes, is the anchor.

    python benchmarks/learn_bingrasp.py                       # the table in docs/results.md
    python benchmarks/learn_bingrasp.py --timesteps 20000 --variants q2f --risk "wang(-0.75)"
    python benchmarks/learn_bingrasp.py --variants q2r --set kappa=0.002 target_lag=1000

``Q2Opt``'s defaults are the CPU recipe (docs/results.md); ``--set KEY=VALUE ...`` changes any
of its settings (``--learning-rate`` etc. are shorthands), for the ablations.

Writes ``<out>/results.md`` (the table), ``<out>/results.json`` (the same, for ``--combine``),
``<out>/<variant>/eval.csv``, ``<out>/<variant>/model.zip`` (the final model) and
``best_model.zip`` (the checkpoint with the highest evaluation success rate on train objects;
the table scores both on the test objects), with ``--checkpoint-freq N`` the model every N env
steps under ``<out>/<variant>/checkpoints/`` (SB3's ``CheckpointCallback``), and a plot of all
learning curves,
``<out>/learning_curves.png``.
Variants run as separate processes (one per core) are put into one table and one plot afterwards
with ``--combine``:

    python benchmarks/learn_bingrasp.py --variants qtopt --out runs/a &
    python benchmarks/learn_bingrasp.py --variants q2f --out runs/b &
    wait; python benchmarks/learn_bingrasp.py --combine runs/a runs/b --out runs/all

A run longer than a session (50 000 wrist steps take ~3 h on 2 cores) is made resumable with
``--resume --checkpoint-freq N``: every N env steps the checkpoint also holds the replay buffer
(its filled rows only: ~2.5 GB at 50 000 wrist transitions, one file per run, deleted when the
run completes), and the same command run again continues from the last checkpoint: the model
with its optimizer and target networks, the replay, the evaluations and training curve up to
that step, the best model and the training time so far. The lost part since that checkpoint is
done again; the continuation is not bit-identical to an uninterrupted run (random states are not
saved), as for any SB3 model saved and loaded. A run killed after its training, while its test
episodes ran, keeps ``model.zip`` and ``trained.json``; the same command then only scores it.

    python benchmarks/learn_bingrasp.py --timesteps 50000 --checkpoint-freq 5000 --resume
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

import grasp_gym  # noqa: F401 - registers BinGrasp-v0 / -v1
from q2opt.cli import ENV_INFO_KEY
from q2opt.evaluation import (
    EvalCsvCallback,
    acting_through,
    evaluate,
    regrasp_after_empty_close,
    scripted_success,
    success_rate,
)
from q2opt.recipe import parse_settings
from sb3_q2opt import Q2Opt


class KeepBestSuccess(BaseCallback):
    """Save ``best_model.zip`` when an evaluation's success rate beats every earlier one.

    Runs after each evaluation of its parent :class:`~q2opt.evaluation.EvalCsvCallback` (an
    evaluation's mean reward would rank a policy that stops at once, -0.01, above one that grasps
    15% of the time over 20 penalised steps).

    :param path: where the best model goes
    """

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path
        self.best = -1.0

    def _on_step(self) -> bool:
        rate = self.parent.rows[-1]["success_rate"]
        if rate > self.best:
            self.best = rate
            self.model.save(self.path)
        return True


class ResumableCheckpoint(CheckpointCallback):
    """SB3's ``CheckpointCallback`` with the replay buffer (``--resume``): every ``save_freq`` env
    steps the model, its replay (without empty rows, :meth:`Q2Opt.save_replay_buffer`) and a copy
    of ``best_model.zip``; then ``resume.json`` names that checkpoint and the training time so
    far, and older replay files are deleted (one per run: ~49 kB a wrist transition)."""

    def __init__(self, save_freq: int, run_dir: Path, train_s_before: float) -> None:
        super().__init__(save_freq, str(run_dir / "checkpoints"), save_replay_buffer=True)
        self.run_dir = run_dir
        self.train_s_before = train_s_before
        self.t0 = time.time()

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq:
            return True
        super()._on_step()
        folder = Path(self.save_path)
        best = self.run_dir / "best_model.zip"
        if best.is_file():
            shutil.copyfile(best, folder / "best_model.zip")
        state = {
            "steps": int(self.num_timesteps),
            "train_s": self.train_s_before + time.time() - self.t0,
        }
        write_atomic(folder / "resume.json", state)  # only now is this checkpoint the one to resume
        keep = Path(self._checkpoint_path("replay_buffer_", extension="pkl")).name
        for old in folder.glob(f"{self.name_prefix}_replay_buffer_*_steps.pkl"):
            if old.name != keep:
                old.unlink()
        return True


TRAINED = "trained.json"  # beside model.zip: the training is complete, only the scoring is left


def write_atomic(path: Path, state: dict) -> None:
    """``state`` as ``path``'s json, the whole file or nothing (a kill leaves the old one)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(state) + "\n")
    tmp.replace(path)


def resume_point(run_dir: Path) -> tuple[Path, Path | None, dict] | None:
    """(model, replay, saved state) to continue the run from, or None to start it afresh: the
    finished model (``trained.json``, no replay: only its test episodes are left) or else the
    last complete checkpoint (``resume.json``)."""
    if (run_dir / TRAINED).is_file() and (run_dir / "model.zip").is_file():
        return run_dir / "model.zip", None, json.loads((run_dir / TRAINED).read_text())
    folder = run_dir / "checkpoints"
    if not (folder / "resume.json").is_file():
        return None
    state = json.loads((folder / "resume.json").read_text())
    n = int(state["steps"])
    model = folder / f"rl_model_{n}_steps.zip"
    replay = folder / f"rl_model_replay_buffer_{n}_steps.pkl"
    if not (model.is_file() and replay.is_file()):
        raise SystemExit(
            f"--resume: {folder / 'resume.json'} names step {n}, but {model.name} or "
            f"{replay.name} is missing; remove {folder} to start again"
        )
    return model, replay, state


def _keep_rows_until(path: Path, steps: int, column: str) -> list[dict[str, str]]:
    """The rows of a csv up to env step ``steps`` (later ones belong to the interrupted part)."""
    if not path.is_file():
        return []
    with open(path) as fh:
        return [r for r in csv.DictReader(fh) if r.get(column) and float(r[column]) <= steps]


def _resume(run_dir: Path, env: Any, point: tuple) -> tuple:
    """Load the model and replay of ``point``; put the logs and best model back as they were
    at that step. Returns (model, what pretrain() reported, train_s so far, eval rows)."""
    model_path, replay_path, state = point
    steps = int(state["steps"])
    if replay_path is None:
        print(
            f"{run_dir.name}: trained to env step {steps} already; scoring {model_path}", flush=True
        )
    else:
        print(f"{run_dir.name}: resuming at env step {steps} from {model_path}", flush=True)
    model = Q2Opt.load(model_path, env=env)
    if replay_path is None:  # finished: its eval rows and best model are the run's own
        rows = _keep_rows_until(run_dir / "eval.csv", steps, "timesteps")
        pretrained = json.loads((run_dir / "pretrain.json").read_text())
        return model, pretrained, float(state["train_s"]), _typed(rows)
    model.load_replay_buffer(replay_path)
    saved_best = model_path.parent / "best_model.zip"
    if saved_best.is_file():
        shutil.copyfile(saved_best, run_dir / "best_model.zip")
    else:
        (run_dir / "best_model.zip").unlink(missing_ok=True)
    logs = run_dir / "logs"
    part = len(list(logs.glob("progress_part*.csv")))
    kept = _keep_rows_until(logs / "progress.csv", steps, "time/total_timesteps")
    if kept:  # SB3's csv logger starts the file again: keep the earlier rows beside it
        with open(logs / f"progress_part{part}.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(kept[0]))
            writer.writeheader()
            writer.writerows(kept)
    rows = _keep_rows_until(run_dir / "eval.csv", steps, "timesteps")
    pretrained = json.loads((run_dir / "pretrain.json").read_text())
    return model, pretrained, float(state["train_s"]), _typed(rows)


def _typed(rows: list[dict[str, str]]) -> list[dict[str, float]]:
    """eval.csv's rows as EvalCsvCallback keeps them."""
    counts = ("timesteps", "episodes")
    return [{k: (int(float(v)) if k in counts else float(v)) for k, v in r.items()} for r in rows]


def train_variant(variant: str, risk: str | None, args: argparse.Namespace, out: Path) -> dict:
    name = variant + (f"-{risk}" if risk else "")
    run_dir = out / name.replace("(", "").replace(")", "")
    run_dir.mkdir(parents=True, exist_ok=True)
    train_kwargs = {
        "image_size": args.image_size,
        "object_split": "train",
        "obs_mode": args.obs_mode,
    }
    test_kwargs = {**train_kwargs, "object_split": "test"}
    env = make_vec_env(args.env, n_envs=1, seed=args.seed, env_kwargs=train_kwargs)
    eval_env = gym.make(args.env, **train_kwargs)
    point = resume_point(run_dir) if args.resume else None
    t0 = time.time()
    if point is None:
        model = Q2Opt(
            "CnnPolicy" if args.obs_mode == "rgb" else "MultiInputPolicy",
            env,
            variant=variant,
            risk=risk,
            seed=args.seed,
            verbose=0,
            **model_settings(args),
        )
        train_s_before, eval_rows = 0.0, []
        for stale in ("eval.csv", "best_model.zip", "logs/progress.csv", TRAINED):
            (run_dir / stale).unlink(missing_ok=True)
        for stale in run_dir.glob("logs/progress_part*.csv"):
            stale.unlink()
        model.set_logger(configure(str(run_dir / "logs"), ["csv"]))
        pretrained = pretrain(model, args)
        (run_dir / "pretrain.json").write_text(json.dumps(pretrained) + "\n")
    elif point[1] is None:  # finished already (trained.json): only the scoring is left
        trained = int(point[2]["steps"])
        if trained < args.timesteps:
            raise SystemExit(
                f"--resume: {run_dir} is trained to {trained} env steps, fewer than "
                f"--timesteps {args.timesteps}, and a finished run keeps no replay to go on "
                f"with; remove {run_dir} to train it again"
            )
        if trained > args.timesteps:  # its results would carry the wrong budget
            raise SystemExit(
                f"--resume: {run_dir} is trained to {trained} env steps, more than --timesteps "
                f"{args.timesteps}; pass --timesteps {trained} to score it, or another --out"
            )
        model, pretrained, train_s_before, eval_rows = _resume(run_dir, env, point)
    else:
        model, pretrained, train_s_before, eval_rows = _resume(run_dir, env, point)
        model.set_logger(configure(str(run_dir / "logs"), ["csv"]))
    # the env it learns on, saved in every checkpoint: `q2opt eval` / `q2opt ensemble` read it
    setattr(model, ENV_INFO_KEY, {"id": args.env, "kwargs": train_kwargs})
    keep_best = KeepBestSuccess(run_dir / "best_model.zip")
    keep_best.best = max((r["success_rate"] for r in eval_rows), default=-1.0)
    rows = EvalCsvCallback(
        eval_env,
        run_dir / "eval.csv",
        eval_freq=args.eval_freq,
        n_eval_episodes=args.eval_episodes,
        seed=args.seed + 1,
        callback_after_eval=keep_best,
        wall_before=train_s_before,  # a resumed run's column counts from its start
    )
    rows.rows = eval_rows
    callbacks: list[BaseCallback] = [rows]
    if args.resume:
        callbacks.append(ResumableCheckpoint(args.checkpoint_freq, run_dir, train_s_before))
        for cb in callbacks:  # one env: their on_step calls are env steps, counted from here on
            cb.n_calls = model.num_timesteps
    elif args.checkpoint_freq:  # models along the way, for close_anatomy.py / acting_critic.py
        callbacks.append(CheckpointCallback(args.checkpoint_freq, str(run_dir / "checkpoints")))
    if model.num_timesteps < args.timesteps:
        model.learn(
            total_timesteps=args.timesteps - model.num_timesteps if point else args.timesteps,
            callback=CallbackList(callbacks),
            reset_num_timesteps=point is None,
            progress_bar=not args.no_progress,
        )
    finished_before = point is not None and point[1] is None
    train_s = train_s_before + (0.0 if finished_before else time.time() - t0)
    if not finished_before:  # (else model.zip is this model already)
        model.save(run_dir / "model.zip")
        if args.keep_replay:  # the replay the run ended with, for stop_probe.py --replay
            model.save_replay_buffer(run_dir / "replay_buffer.pkl")
        if args.resume:  # killed while scoring, the same command scores this model again
            write_atomic(run_dir / TRAINED, {"steps": int(model.num_timesteps), "train_s": train_s})
    for replay in run_dir.glob("checkpoints/rl_model_replay_buffer_*_steps.pkl"):
        replay.unlink()  # the run is complete: its replay is not needed to resume any more
    (run_dir / "checkpoints" / "resume.json").unlink(missing_ok=True)
    test_env = gym.make(args.env, **test_kwargs)
    test_seed = args.seed + 2  # the scripted policy's test episodes too (see main)
    test_episodes = evaluate(model, test_env, args.test_episodes, test_seed)
    test = success_rate(test_episodes)
    # the same weights acting through the other network (θ or θ̄1; docs/results.md 1f)
    acting = model.policy.cem_config.acting_critic
    other = "average" if acting == "online" else "online"
    with acting_through(model, other):
        by_critic = {
            acting: test,
            other: success_rate(evaluate(model, test_env, args.test_episodes, test_seed)),
        }
    empty_close, regrasp = regrasp_after_empty_close(test_episodes)
    steps, train_success = _rollout_curve(run_dir)
    after = [y for x, y in zip(steps, train_success, strict=True) if x >= args.no_collapse_after]
    test_best = float("nan")
    if (run_dir / "best_model.zip").is_file():  # model selection on train objects, test held out
        best = Q2Opt.load(run_dir / "best_model.zip", device=model.device)
        test_best = success_rate(evaluate(best, test_env, args.test_episodes, test_seed))
    for e in (env, eval_env, test_env):
        e.close()
    return {
        "name": name,
        "test_success": test,
        "test_success_best": test_best,
        "test_success_online": by_critic["online"],
        "test_success_average": by_critic["average"],
        "best_eval": max((r["success_rate"] for r in rows.rows), default=float("nan")),
        "empty_close": empty_close,
        "regrasp": regrasp,
        "mean_length": float(sum(len(ep) for ep in test_episodes) / len(test_episodes)),
        "train_min_after": min(after, default=float("nan")),
        "train_s": train_s,
        "csv": run_dir / "eval.csv",
        **pretrained,
    }


def pretrain(model: Q2Opt, args: argparse.Namespace) -> dict[str, Any]:
    """``--pretrain DATASET``: the dataset's transitions start the model's replay, and the critic
    takes ``--pretrain-steps`` gradient steps on them before it learns online (the paper's
    real-world recipe: offline data first). Its transitions go in as the teacher's (a model with
    ``n_steps_on="teacher"`` takes their n-step returns). Returns what the table reports of it."""
    if not args.pretrain:
        return {}
    from sb3_q2opt import datasets

    ds = datasets.load(args.pretrain, data_path=args.data_path)
    # --replay-from: another dataset starts the replay; the critic still pretrains on --pretrain's
    fill = datasets.load(args.replay_from, data_path=args.data_path) if args.replay_from else ds
    added = model.warm_start(fill)
    if args.pretrain_steps:
        model.learn_offline(ds, args.pretrain_steps)
    out = {"pretrain_episodes": int(ds.total_episodes), "pretrain_transitions": added}
    if args.replay_from:
        out["replay_episodes"] = int(fill.total_episodes)
    return out


def model_settings(args: argparse.Namespace) -> dict[str, Any]:
    """``Q2Opt`` keyword arguments: the shorthand flags that were given, then ``--set``."""
    flags = {
        "exploration_steps": args.exploration_steps,
        "batch_size": args.batch_size,
        "gradient_steps": args.gradient_steps,
        "train_freq": args.train_freq,
        "learning_rate": args.learning_rate,
        "policy_tau_sampling": args.policy_tau_sampling,
    }
    return {**{k: v for k, v in flags.items() if v is not None}, **parse_settings(args.set)}


def read_results(run_out: Path) -> tuple[str, float, list[dict]]:
    """(header line, scripted success, rows) from the ``results.json`` of a finished run."""
    path = run_out / "results.json"
    if not path.is_file():
        raise SystemExit(f"--combine: {path} does not exist (is {run_out} a finished run's --out?)")
    saved = json.loads(path.read_text())
    rows = [{**r, "csv": run_out / r["csv"]} for r in saved["results"]]
    return saved["header"], float(saved["scripted"]), rows


def write_table(header: str, scripted: float, results: list[dict], out: Path) -> str:
    """Write ``out/results.md`` (header line, then the table) and ``out/results.json`` (the same,
    for ``--combine``, eval.csv paths relative to ``out``); return the table's text."""
    lines = [
        header,
        "",
        "| policy | test success, final model | the same acting with θ / θ̄1 | best eval (train "
        "objects) | test success, best-eval checkpoint | closed on nothing / re-opened after | "
        "episode length | training success, lowest after 10k | train time (s) |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| scripted exploration | {scripted:.2f} | | | | | | | |",
    ]

    def num(r: dict, key: str) -> str:  # keys absent in older results.json, or nan
        value = r.get(key, float("nan"))
        return "" if math.isnan(value) else f"{value:.2f}"

    for r in results:
        lines.append(
            f"| {r['name']} | {r['test_success']:.2f} | "
            f"{num(r, 'test_success_online')} / {num(r, 'test_success_average')} | "
            f"{r['best_eval']:.2f} | "
            f"{num(r, 'test_success_best')} | {num(r, 'empty_close')} / {num(r, 'regrasp')} | "
            f"{num(r, 'mean_length')} | {num(r, 'train_min_after')} | {r['train_s']:.0f} |"
        )
    table = "\n".join(lines)
    (out / "results.md").write_text(table + "\n")
    rows = [{**r, "csv": os.path.relpath(r["csv"], out)} for r in results]
    saved = {"header": header, "scripted": scripted, "results": rows}
    (out / "results.json").write_text(json.dumps(saved, indent=1) + "\n")
    return table


def combine(dirs: list[str], out: Path) -> None:
    """One table and one plot from runs made with the same settings in separate processes."""
    header, scripted, results = None, None, []
    for d in dirs:
        h, sc, rows = read_results(Path(d))
        if header is not None and (h != header or sc != scripted):
            raise SystemExit(
                f"--combine: {d} was run with other settings or test episodes:\n  {h} "
                f"(scripted {sc})\nvs\n  {header} (scripted {scripted})"
            )
        header, scripted = h, sc
        results += rows
    out.mkdir(parents=True, exist_ok=True)
    table = write_table(header, scripted, results, out)
    plot(results, scripted, out / "learning_curves.png")
    print(table)


def _rollout_curve(run_dir: Path) -> tuple[list[int], list[float]]:
    """Success of the training episodes (SB3's ``rollout/success_rate``: the last 100 episodes)."""
    logs = run_dir / "logs"
    # a resumed run (--resume): the rows of its earlier parts, then of the last one
    parts = sorted(
        logs.glob("progress_part*.csv"), key=lambda p: int(p.stem[len("progress_part") :])
    )
    xs, ys = [], []
    for path in [*parts, logs / "progress.csv"]:
        if not path.is_file():
            continue
        with open(path) as fh:
            for row in csv.DictReader(fh):
                if row.get("rollout/success_rate") and row.get("time/total_timesteps"):
                    xs.append(int(float(row["time/total_timesteps"])))
                    ys.append(float(row["rollout/success_rate"]))
    return xs, ys


def plot(results: list[dict], scripted: float, path: Path) -> None:
    """Left: deterministic evaluations; right: the training episodes themselves."""
    # lazily: matplotlib takes about a second to import and only the plot needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), dpi=100, sharey=True)
    for r in results:
        rows = []  # no eval.csv when --timesteps < --eval-freq: the run had no evaluation
        if Path(r["csv"]).is_file():
            with open(r["csv"]) as fh:
                rows = list(csv.DictReader(fh))
        (line,) = ax.plot(
            [int(x["timesteps"]) for x in rows],
            [float(x["success_rate"]) for x in rows],
            marker="o",
            ms=3,
            label=r["name"],
        )
        xs, ys = _rollout_curve(Path(r["csv"]).parent)
        ax2.plot(xs, ys, color=line.get_color(), lw=1.2, label=r["name"])
    for a in (ax, ax2):
        a.axhline(scripted, color="gray", ls="--", label=f"scripted ({scripted:.0%}, test objects)")
        a.set_xlabel("environment steps")
        a.set_ylim(-0.02, 1.02)
        a.grid(alpha=0.3)
    ax.set_ylabel("success rate")
    ax.set_title("evaluations: deterministic CEM, train objects", fontsize=9)
    ax2.set_title("training episodes (scripted, then ε-greedy): last 100", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", default="BinGrasp-v1", help="BinGrasp-v1, or BinGrasp-v0 (old runs)")
    p.add_argument("--variants", nargs="+", default=["qtopt", "q2r", "q2f"])
    p.add_argument("--risk", default=None, help="risk spec for q2f/q2r runs")
    p.add_argument(
        "--policy-tau-sampling",
        choices=("stratified", "uniform"),
        default=None,
        help="q2f: how the K levels tau'' scored by CEM are drawn (Q2Opt's policy_tau_sampling)",
    )
    p.add_argument("--timesteps", type=int, default=6000)
    p.add_argument("--exploration-steps", type=int, default=None, help="default: Q2Opt's")
    p.add_argument("--batch-size", type=int, default=None, help="default: Q2Opt's")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument(
        "--obs-mode",
        choices=["rgb", "rgb_proprio", "rgb_wrist_proprio"],
        default="rgb_proprio",
        help="rgb_proprio adds QT-Opt's state (gripper command and measured closure, height, "
        "steps left); rgb_wrist_proprio adds a wrist camera's image too",
    )
    p.add_argument("--gradient-steps", type=int, default=None, help="per update; Q2Opt's")
    p.add_argument("--train-freq", type=int, default=None, help="env steps between updates")
    p.add_argument("--learning-rate", type=float, default=None, help="Adam; default: Q2Opt's")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Q2Opt settings")
    p.add_argument(
        "--pretrain",
        metavar="DATASET",
        default=None,
        help="a Minari dataset id (e.g. critic_probe.py's scripted episodes): its transitions "
        "start the replay, and the critic trains on them for --pretrain-steps first; the "
        "table's env steps do not include the dataset's",
    )
    p.add_argument("--pretrain-steps", type=int, default=0, help="offline gradient steps")
    p.add_argument(
        "--replay-from",
        metavar="DATASET",
        default=None,
        help="with --pretrain: this dataset's transitions start the replay instead of "
        "--pretrain's (the critic still pretrains on --pretrain), e.g. a smaller one, so that "
        "the online steps are a larger share of each batch",
    )
    p.add_argument("--data-path", default=None, help="datasets root of --pretrain, --replay-from")
    p.add_argument(
        "--no-collapse-after",
        type=int,
        default=10_000,
        help="the table's lowest training success (last 100 episodes) counts from this step",
    )
    p.add_argument("--eval-freq", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument(
        "--checkpoint-freq",
        type=int,
        default=0,
        help="also save the model every N env steps (<variant>/checkpoints/rl_model_<N>_steps.zip)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="with --checkpoint-freq: each checkpoint also saves the replay buffer, and a run "
        "whose --out holds one continues from its last checkpoint instead of starting again",
    )
    p.add_argument(
        "--keep-replay",
        action="store_true",
        help="save the final replay buffer as <variant>/replay_buffer.pkl (what the critic was "
        "trained on: benchmarks/stop_probe.py --replay); large (~2.5 GB at 50k steps, 64 px)",
    )
    p.add_argument("--test-episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/learn_bingrasp")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--combine",
        nargs="+",
        metavar="DIR",
        help="no training: merge the results.json and curves of finished runs (their --out dirs)",
    )
    args = p.parse_args()
    if args.combine:
        combine(args.combine, Path(args.out))
        return
    if args.pretrain_steps < 0 or (args.pretrain_steps and not args.pretrain):
        p.error("--pretrain-steps needs --pretrain DATASET and is an int >= 0")
    if args.checkpoint_freq < 0:
        p.error(f"--checkpoint-freq must be >= 0 env steps, got {args.checkpoint_freq}")
    if args.replay_from and not args.pretrain:
        p.error("--replay-from needs --pretrain DATASET (the data the critic pretrains on)")
    # before the scripted policy's test episodes: a wrong name fails at once
    from sb3_q2opt import datasets

    for flag, name in (("--pretrain", args.pretrain), ("--replay-from", args.replay_from)):
        if name:
            try:
                datasets.load(name, data_path=args.data_path)
            except datasets.DatasetError as exc:
                p.error(f"{flag}: {exc}")
    if args.resume and not args.checkpoint_freq:
        p.error("--resume needs --checkpoint-freq N (the steps between resumable checkpoints)")
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    test_kwargs = {"image_size": args.image_size, "object_split": "test", "obs_mode": args.obs_mode}
    test_env = gym.make(args.env, **test_kwargs)
    scripted = scripted_success(test_env, args.test_episodes, args.seed + 2)
    test_env.close()
    results = [train_variant(v, args.risk, args, out) for v in args.variants]
    header = (
        f"{args.env} {args.image_size}x{args.image_size}, {args.timesteps} env steps, obs "
        f"{args.obs_mode}, Q2Opt defaults + {model_settings(args) or 'nothing'}, seed "
        f"{args.seed}; test objects, {args.test_episodes} episodes"
    )
    if args.pretrain:
        n = results[0].get("pretrain_episodes")
        filled = results[0].get("replay_episodes", n)
        header += (
            f"; replay started with {filled} episodes of {args.replay_from or args.pretrain}, "
            f"{args.pretrain_steps} offline gradient steps first"
            + (f" on the {n} of {args.pretrain}" if args.replay_from else "")
        )
    table = write_table(header, scripted, results, out)
    plot(results, scripted, out / "learning_curves.png")
    print(table)


if __name__ == "__main__":
    main()
