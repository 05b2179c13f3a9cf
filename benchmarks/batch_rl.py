"""The paper's batch-RL experiment (Q2-Opt, "Batch RL and Exploitation") on BinGrasp-v1.

Builds three Minari datasets on the *train* objects:

1. ``online``: every transition of an online QT-Opt run (``Q2Opt(variant="qtopt")`` trained for
   ``--online-steps`` env steps, scripted exploration first, then epsilon-greedy CEM), exported
   with ``sb3_q2opt.datasets.export_replay_buffer``. ``--online-run DIR`` takes a finished run's
   replay instead: a ``learn_bingrasp.py --keep-replay`` folder (``DIR/model.zip`` and
   ``DIR/replay_buffer.pkl``), such as experiment 1's QT-Opt run of the same seed
   (``benchmarks/reproduce.py batch_rl`` does this), and no online run is trained here;
2. ``scripted``: the scripted exploration policy (``collect(policy="scripted")``; paper: 46%);
3. ``oracle``: the privileged near-optimal :class:`grasp_gym.policies.OracleGraspPolicy`
   (paper: 89%), ``collect(policy="oracle")``, which binds it to collect's own env.

Then trains QT-Opt, Q2R-Opt and Q2F-Opt offline on each (``model.learn_offline``), evaluates
them every ``--eval-every`` gradient steps on held-out *test* objects (deterministic CEM, the same
seeded episodes for every model), and writes ``<out>/results.md`` (the table), ``<out>/curves.csv``
and ``<out>/batch_rl.png`` (learning curves). The paper's finding: no method reaches the online
policy, and nothing learns from near-optimal data alone.

Every model is kept (``<out>/models/<method>_<dataset>.zip``, the online run's as
``online_qtopt.zip``). A rerun with the same ``--out`` reuses the datasets that are complete
(the same episode count; the online one with its model) and rebuilds the others; ``--fresh``
rebuilds all. It also reuses each offline model that an earlier run finished with the same
settings (``<method>_<dataset>.json``: its curve and time), so an interrupted run resumes at the
first model it had not finished, and that model at its last curve point (every ``--eval-every``
gradient steps it is saved as ``<method>_<dataset>.partial.zip``). ``--obs-mode`` and
``--set KEY=VALUE`` give every model the observation and the ``Q2Opt`` settings of a recipe
(``benchmarks/reproduce.py batch_rl`` passes its own).

    python benchmarks/batch_rl.py --quick                     # smoke test, about a minute
    python benchmarks/batch_rl.py                             # the run in docs/batch_rl.md
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from tqdm.auto import tqdm

import grasp_gym  # noqa: F401  (registers BinGrasp-v1)
from q2opt.recipe import parse_settings
from sb3_q2opt import Q2Opt, datasets
from sb3_q2opt.protocol import make_named_policy
from sb3_q2opt.rollout import run_episodes

METHODS = ("qtopt", "q2r", "q2f")
DATASETS = ("online", "scripted", "oracle")
#: the settings a dataset depends on: a rerun with other values rebuilds every dataset
DATA_SETTINGS = (
    "image_size",
    "obs_mode",
    "seed",
    "episodes",
    "oracle_epsilon",
    "online_steps",
    "online_run",
    "exploration_steps",
    "learning_starts",
    "train_freq",
    "batch_size",
    "set",
)
PAPER = {  # the paper's batch-RL table is qualitative here: the collecting policies' success
    "scripted": 0.46,
    "oracle": 0.89,
}


def _env_kwargs(args: argparse.Namespace, split: str) -> dict[str, Any]:
    return {"image_size": args.image_size, "object_split": split, "obs_mode": args.obs_mode}


def _make_vec(args: argparse.Namespace, split: str, seed: int):
    return make_vec_env("BinGrasp-v1", n_envs=1, seed=seed, env_kwargs=_env_kwargs(args, split))


def episode_successes(dataset: Any) -> np.ndarray:
    """Per-episode success of a BinGrasp dataset (a success's last reward is 1; 0.99 on v0)."""
    out = []
    for episode in dataset.iterate_episodes():
        rewards = np.asarray(episode.rewards)
        ended = bool(np.asarray(episode.terminations)[-1])
        out.append(bool(ended and rewards[-1] > 0.5))
    return np.asarray(out, dtype=bool)


def _success_rate(
    env: gym.Env, policy: Any, seeds: list[int | None], desc: str, args: argparse.Namespace
) -> float:
    """Success rate of ``policy`` over one episode per reset seed (then closes ``env``)."""
    with tqdm(total=len(seeds), desc=desc, unit="ep", leave=False, disable=args.no_progress) as bar:
        episodes = run_episodes(
            env, policy, len(seeds), seeds=seeds, on_episode=lambda _: bar.update(1)
        )
    env.close()
    return float(np.mean([bool(e.success) for e in episodes]))


def evaluate(model: Any, args: argparse.Namespace, episodes: int, desc: str = "eval") -> float:
    """Success rate of ``model`` (deterministic CEM) on seeded test-object episodes.

    The first reset is seeded and the env's RNG continues from there: the same episodes for
    every model.
    """
    env = gym.make("BinGrasp-v1", **_env_kwargs(args, "test"))
    seeds = [args.seed + 10_000] + [None] * (episodes - 1)
    return _success_rate(env, model, seeds, desc, args)


def _new_model(variant: str, env: Any, args: argparse.Namespace, **kwargs: Any) -> Q2Opt:
    """A model with this run's sizes, then ``--set``'s settings (which win over ``kwargs``)."""
    return Q2Opt(
        "CnnPolicy" if args.obs_mode == "rgb" else "MultiInputPolicy",
        env,
        variant=variant,
        seed=args.seed,
        verbose=0,
        **{"batch_size": args.batch_size, **kwargs, **parse_settings(args.set)},
    )


def _reuse(dataset_id: str, data_path: Path, episodes: int | None) -> Any:
    """The dataset if a finished earlier run left it complete (``episodes`` of them, when
    given), else None, with what was there removed."""
    try:
        ds = datasets.load(dataset_id, data_path=data_path)
    except datasets.DatasetError:
        ds = None
    if ds is not None and (episodes is None or ds.total_episodes == episodes):
        print(f"reusing {dataset_id} ({ds.total_episodes} episodes, {ds.total_steps} steps)")
        return ds
    folder = data_path / dataset_id
    if folder.exists():
        shutil.rmtree(folder)
    return None


def build_online(args: argparse.Namespace, data_path: Path) -> tuple[Any, float]:
    """Train QT-Opt online, export its replay buffer; return it and the online policy's success."""
    models = Path(args.out) / "models"
    saved = models / "online_qtopt.json"
    if saved.is_file() and (models / "online_qtopt.zip").is_file():
        dataset = _reuse("bingrasp/online-v0", data_path, None)
        if dataset is not None:
            return dataset, float(json.loads(saved.read_text())["success"])
    else:  # a dataset without its model: rebuild both
        _reuse("bingrasp/online-v0", data_path, episodes=-1)
    env = _make_vec(args, "train", args.seed)
    model = _new_model(
        "qtopt",
        env,
        args,
        buffer_size=max(args.online_steps, 1),
        learning_starts=min(args.learning_starts, args.online_steps),
        exploration_steps=min(args.exploration_steps, args.online_steps),
        train_freq=args.train_freq,
    )
    model.learn(total_timesteps=args.online_steps, progress_bar=not args.no_progress)
    dataset = datasets.export_replay_buffer(
        model,
        "bingrasp/online-v0",
        data_path=data_path,
        description=f"all transitions of an online QT-Opt run ({args.online_steps} env steps)",
    )
    success = evaluate(model, args, args.eval_episodes, desc="eval online policy")
    models.mkdir(parents=True, exist_ok=True)
    model.save(models / "online_qtopt.zip")
    saved.write_text(json.dumps({"success": success}))
    env.close()
    return dataset, success


def adopt_online(args: argparse.Namespace, data_path: Path) -> tuple[Any, float]:
    """``--online-run DIR``: export a finished online run's replay (``DIR/replay_buffer.pkl``)
    as the online dataset and score its model (``DIR/model.zip``) on this run's test episodes;
    return both. Reused when an earlier call made them from the same run."""
    run = Path(args.online_run)
    saved = Path(args.out) / "models" / "online_qtopt.json"
    made = json.loads(saved.read_text()) if saved.is_file() else {}
    if made.get("run") == str(run.resolve()):
        dataset = _reuse("bingrasp/online-v0", data_path, None)
        if dataset is not None:
            return dataset, float(made["success"])
    else:
        _reuse("bingrasp/online-v0", data_path, episodes=-1)
    env = _make_vec(args, "train", args.seed)
    try:  # SB3 checks that the run's spaces are this env's
        model = Q2Opt.load(run / "model.zip", env=env, device="cpu")
    except ValueError as err:
        env.close()
        raise SystemExit(
            f"--online-run {run}: its model does not fit this run's --image-size "
            f"{args.image_size} --obs-mode {args.obs_mode} ({str(err).splitlines()[0][:120]})"
        ) from None
    model.load_replay_buffer(run / "replay_buffer.pkl")
    dataset = datasets.export_replay_buffer(
        model,
        "bingrasp/online-v0",
        data_path=data_path,
        description=f"every transition in the replay of the online run {run} "
        f"({model.num_timesteps} env steps, and whatever its replay started with)",
    )
    env.close()
    model.replay_buffer = None  # gigabytes: not needed to act
    success = evaluate(model, args, args.eval_episodes, desc="eval online policy")
    saved.parent.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps({"success": success, "run": str(run.resolve())}))
    return dataset, success


def build_collected(args: argparse.Namespace, data_path: Path, policy: str) -> Any:
    """A dataset of ``policy``'s episodes ("scripted" or "oracle"), recorded with ``collect``."""
    dataset = _reuse(f"bingrasp/{policy}-v0", data_path, args.episodes)
    if dataset is not None:
        return dataset
    return datasets.collect(
        "BinGrasp-v1",
        env_kwargs=_env_kwargs(args, "train"),
        policy=policy,
        epsilon=args.oracle_epsilon if policy == "oracle" else 0.0,
        episodes=args.episodes,
        dataset_id=f"bingrasp/{policy}-v0",
        seed=args.seed,
        progress_bar=not args.no_progress,
        data_path=data_path,
    )


def oracle_success(args: argparse.Namespace, split: str, episodes: int) -> float:
    """Success of the env's oracle (policy seed ``args.seed``) on env seeds 0..episodes-1."""
    env = gym.make("BinGrasp-v1", **_env_kwargs(args, split))
    oracle = make_named_policy(env, "oracle", args.seed)
    return _success_rate(env, oracle, list(range(episodes)), f"oracle {split}", args)


#: what an offline model depends on beyond its dataset's settings: a model saved with other
#: values is trained again
TRAIN_SETTINGS = ("gradient_steps", "eval_every", "curve_episodes", "eval_episodes")


def _trained_with(args: argparse.Namespace) -> dict[str, Any]:
    return {k: vars(args)[k] for k in (*DATA_SETTINGS, *TRAIN_SETTINGS)}


def train_offline(
    variant: str, dataset: Any, name: str, args: argparse.Namespace
) -> tuple[list[tuple[int, float]], float]:
    """Offline training with a learning curve: (gradient steps, test success) pairs, and the
    seconds it took. A model an earlier run finished with the same settings (its
    ``models/<variant>_<name>.json`` beside the ``.zip``) is reused with its curve, so an
    interrupted experiment resumes at the first model it had not finished, and that model at its
    last curve point (:func:`_resume`)."""
    models = Path(args.out) / "models"
    record = models / f"{variant}_{name}.json"
    earlier = _made_with(record, args)
    if earlier is not None:
        print(f"  {variant:5s} on {name:8s}: reusing {record.with_suffix('.zip')}", flush=True)
        return _curve(earlier), float(earlier["seconds"])
    record.unlink(missing_ok=True)
    start = time.time()
    env = _make_vec(args, "train", args.seed)
    partial = models / f"{variant}_{name}.partial.json"
    model, curve, before = _resume(partial, env, args)
    if model is None:
        model = _new_model(variant, env, args, learning_starts=0, exploration_steps=0)
    else:
        print(f"  {variant:5s} on {name:8s}: resuming at {curve[-1][0]} gradient steps", flush=True)
    done = curve[-1][0] if curve else 0
    while done < args.gradient_steps:
        n = min(args.eval_every, args.gradient_steps - done)
        model.learn_offline(dataset, gradient_steps=n, progress_bar=not args.no_progress)
        done += n
        final = done >= args.gradient_steps
        episodes = args.eval_episodes if final else args.curve_episodes
        success = evaluate(model, args, episodes, desc=f"eval {variant}/{name}@{done}")
        curve.append((done, success))
        print(f"  {variant:5s} on {name:8s}: {done:5d} gradient steps -> {success:.2f}", flush=True)
        if not final:  # a model stopped here goes on from this point, not from step 0
            _save(model, partial, args, curve, before + time.time() - start)
    env.close()
    seconds = before + time.time() - start
    _save(model, record, args, curve, seconds)  # only now is it finished
    partial.unlink(missing_ok=True)
    partial.with_suffix(".zip").unlink(missing_ok=True)
    return curve, seconds


def _made_with(record: Path, args: argparse.Namespace) -> dict[str, Any] | None:
    """A model's record (``.json``, written by :func:`_save`) if it and its ``.zip`` exist and it
    was made with these settings, else None."""
    if record.is_file() and record.with_suffix(".zip").is_file():
        made = json.loads(record.read_text())
        if made.get("settings") == json.loads(json.dumps(_trained_with(args))):
            return made
    return None


def _curve(made: dict[str, Any]) -> list[tuple[int, float]]:
    return [(int(n), float(v)) for n, v in made["curve"]]


def _save(
    model: Q2Opt,
    record: Path,
    args: argparse.Namespace,
    curve: list[tuple[int, float]],
    seconds: float,
) -> None:
    """The model beside its record (settings, curve, seconds), the record last: a record means
    its model is whole."""
    record.parent.mkdir(parents=True, exist_ok=True)
    model.save(record.with_suffix(".zip"))
    made = {"settings": _trained_with(args), "curve": curve, "seconds": seconds}
    record.write_text(json.dumps(made, indent=1))


def _resume(
    partial: Path, env: Any, args: argparse.Namespace
) -> tuple[Q2Opt | None, list[tuple[int, float]], float]:
    """The model, curve and seconds that an interrupted :func:`train_offline` saved at its last
    curve point (``<method>_<dataset>.partial.zip`` and ``.json``) with these settings, or
    ``(None, [], 0.0)``. The resumed model has its optimiser, target network and update count,
    so its dataset sampler draws the batches an uninterrupted run would (``learn_offline`` seeds
    it from the seed and the updates made); torch's random state (CEM, quantile fractions) starts
    anew, so the run is not bit-identical to one that was not stopped."""
    made = _made_with(partial, args)
    if made is not None:
        return (
            Q2Opt.load(partial.with_suffix(".zip"), env=env),
            _curve(made),
            float(made["seconds"]),
        )
    partial.unlink(missing_ok=True)
    partial.with_suffix(".zip").unlink(missing_ok=True)
    return None, [], 0.0


def results_table(
    args: argparse.Namespace,
    collected: dict[str, float],
    online_success: float,
    final: dict[tuple[str, str], float],
) -> str:
    """The markdown table: rows are datasets (with the collecting policy's success)."""
    names = {
        "online": "all transitions of the online QT-Opt run",
        "scripted": "scripted exploration policy",
        "oracle": "near-optimal oracle (OracleGraspPolicy)",
    }
    lines = [
        "| dataset (collecting policy's success in it) | QT-Opt | Q2R-Opt | Q2F-Opt |",
        "|---|---|---|---|",
    ]
    for d in DATASETS:
        if d not in collected:
            continue
        paper = f"; paper {PAPER[d]:.0%}" if d in PAPER else ""
        cells = [f"{final[(m, d)]:.2f}" if (m, d) in final else "—" for m in METHODS]
        lines.append(f"| {names[d]} ({collected[d]:.0%}{paper}) | " + " | ".join(cells) + " |")
    lines.append(
        f"| *online QT-Opt policy itself (reference)* | {online_success:.2f} | | |"
        if "online" in collected
        else ""
    )
    return "\n".join(line for line in lines if line)


def plot(
    curves: dict[tuple[str, str], list[tuple[int, float]]],
    online_success: float | None,
    path: Path,
) -> None:
    import matplotlib  # lazy: only the full run plots, the tests and --oracle-only do not

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = [d for d in DATASETS if any(k[1] == d for k in curves)]
    fig, axes = plt.subplots(1, len(datasets), figsize=(4 * len(datasets), 3.3), dpi=100)
    axes = np.atleast_1d(axes)
    labels = {"qtopt": "QT-Opt", "q2r": "Q2R-Opt", "q2f": "Q2F-Opt"}
    for ax, d in zip(axes, datasets, strict=True):
        for m in METHODS:
            if (m, d) in curves:
                xs, ys = zip(*curves[(m, d)], strict=True)
                ax.plot(xs, ys, marker="o", ms=3, label=labels[m])
        if online_success is not None:
            ax.axhline(online_success, color="gray", ls="--", label="online QT-Opt")
        ax.set_title(f"dataset: {d}")
        ax.set_xlabel("gradient steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (test objects)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--image-size", type=int, default=None, help="64 (--quick: 48)")
    p.add_argument(
        "--obs-mode",
        choices=["rgb", "rgb_proprio", "rgb_wrist_proprio"],
        default="rgb_proprio",
        help="BinGrasp's observation for every dataset and model (default: the recipe's)",
    )
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Q2Opt settings")
    p.add_argument(
        "--oracle-epsilon",
        type=float,
        default=0.0,
        help="share of random actions in the oracle's dataset (the paper's is 89%% successful)",
    )
    p.add_argument(
        "--fresh", action="store_true", help="rebuild the datasets and models of an earlier run"
    )
    p.add_argument("--episodes", type=int, default=120, help="episodes per collected dataset")
    p.add_argument("--online-steps", type=int, default=600, help="env steps of the online run")
    p.add_argument(
        "--online-run",
        metavar="DIR",
        help="the online dataset from this finished run's replay (a learn_bingrasp.py "
        "--keep-replay <out>/<variant> folder: model.zip, replay_buffer.pkl), not a run here",
    )
    p.add_argument("--exploration-steps", type=int, default=300, help="scripted steps, online")
    p.add_argument("--learning-starts", type=int, default=150, help="online run")
    p.add_argument("--train-freq", type=int, default=2, help="online env steps per grad step")
    p.add_argument("--gradient-steps", type=int, default=240, help="offline, per method")
    p.add_argument("--eval-every", type=int, default=120, help="gradient steps between evals")
    p.add_argument("--curve-episodes", type=int, default=8, help="episodes per curve point")
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes of the final eval")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=DATASETS)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/batch_rl")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a ~1 minute smoke test")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--oracle-only",
        type=int,
        default=0,
        metavar="N",
        help="only measure OracleGraspPolicy's success on N train and N test episodes",
    )
    args = p.parse_args(argv)
    if args.image_size is None:
        args.image_size = 48 if args.quick else 64
    if args.quick:
        args.episodes, args.online_steps = 4, 60
        args.exploration_steps, args.learning_starts, args.train_freq = 40, 40, 4
        args.gradient_steps, args.eval_every, args.curve_episodes = 4, 2, 1
        args.eval_episodes, args.batch_size = 2, 8
        if args.out == "runs/batch_rl":
            args.out = "runs/batch_rl_quick"
    for name in ("episodes", "online_steps", "gradient_steps", "eval_every", "eval_episodes"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0.0 <= args.oracle_epsilon <= 1.0:
        raise SystemExit(f"--oracle-epsilon must be in [0, 1], got {args.oracle_epsilon}")
    try:
        parse_settings(args.set)
    except ValueError as err:
        raise SystemExit(f"--set: {err}") from None
    if args.online_run is not None:
        run = Path(args.online_run)
        for name in ("model.zip", "replay_buffer.pkl"):
            if not (run / name).is_file():
                raise SystemExit(
                    f"--online-run {run}: no {name} there (a finished learn_bingrasp.py "
                    "--keep-replay run folder has both)"
                )
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.oracle_only:
        rates = {s: oracle_success(args, s, args.oracle_only) for s in ("train", "test")}
        print(f"OracleGraspPolicy, {args.image_size}x{args.image_size}, env seeds 0..", end="")
        print(f"{args.oracle_only - 1}: " + ", ".join(f"{k} {v:.2f}" for k, v in rates.items()))
        return {"oracle_success": rates}
    out = Path(args.out)
    data_path = out / "datasets"
    made_with = {k: vars(args)[k] for k in DATA_SETTINGS}
    record = data_path / "settings.json"
    if data_path.exists() and (
        args.fresh or not record.is_file() or json.loads(record.read_text()) != made_with
    ):
        shutil.rmtree(data_path)  # other settings (or --fresh): no dataset of it is reused
        for made in (out / "models").glob("*.json"):  # nor a model trained on one
            made.unlink()
    data_path.mkdir(parents=True, exist_ok=True)
    record.write_text(json.dumps(made_with, indent=1))
    t0 = time.time()
    timings: dict[str, float] = {}
    datasets: dict[str, Any] = {}
    online_success = float("nan")
    for d in args.datasets:
        start = time.time()
        if d == "online":
            build = build_online if args.online_run is None else adopt_online
            datasets[d], online_success = build(args, data_path)
        elif d == "scripted":
            datasets[d] = build_collected(args, data_path, "scripted")
        else:
            datasets[d] = build_collected(args, data_path, "oracle")
        timings[f"build {d}"] = time.time() - start
    collected = {d: float(episode_successes(ds).mean()) for d, ds in datasets.items()}
    sizes = {d: int(ds.total_steps) for d, ds in datasets.items()}
    counts = {d: int(ds.total_episodes) for d, ds in datasets.items()}
    for d in datasets:
        print(f"dataset {d}: {counts[d]} episodes, {sizes[d]} steps, {collected[d]:.0%} success")
    if "online" in datasets:
        print(f"online QT-Opt policy on test objects: {online_success:.2f}")
    curves: dict[tuple[str, str], list[tuple[int, float]]] = {}
    summary: dict[str, Any] = {}
    for d, ds in datasets.items():
        for m in args.methods:
            curves[(m, d)], timings[f"{m} on {d}"] = train_offline(m, ds, d, args)
            # Written after every method, so an interrupted run keeps what finished.
            header, table, summary = write_results(
                args,
                out,
                collected,
                sizes,
                online_success,
                curves,
                timings,
                time.time() - t0,
                episodes=counts,
            )
    print(header + "\n\n" + table)
    return summary


def online_run(args: argparse.Namespace) -> str:
    """What the online dataset is, in a few words."""
    if args.online_run is None:
        return f"{args.online_steps} env steps"
    return f"the replay of {args.online_run}"


def write_results(
    args: argparse.Namespace,
    out: Path,
    collected: dict[str, float],
    sizes: dict[str, int],
    online_success: float,
    curves: dict[tuple[str, str], list[tuple[int, float]]],
    timings: dict[str, float],
    wall: float,
    episodes: dict[str, int] | None = None,
) -> tuple[str, str, dict[str, Any]]:
    """Write results.md, curves.csv, summary.json and batch_rl.png under ``out`` (``sizes``
    and ``episodes``: each dataset's steps and episodes)."""
    final = {k: c[-1][1] for k, c in curves.items()}
    table = results_table(args, collected, online_success, final)
    header = (
        f"BinGrasp-v1 {args.image_size}x{args.image_size} {args.obs_mode}, Q2Opt defaults + "
        f"{parse_settings(args.set) or 'nothing'}; datasets on train objects "
        f"({args.episodes} episodes each; online run {online_run(args)}); "
        f"{args.gradient_steps} offline gradient steps per method, batch {args.batch_size}; "
        f"success on test objects over {args.eval_episodes} seeded episodes (deterministic CEM); "
        f"seed {args.seed}; wall clock {wall / 60:.1f} min"
    )
    (out / "results.md").write_text(header + "\n\n" + table + "\n")
    with open(out / "curves.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "dataset", "gradient_steps", "success_rate"])
        for (m, d), c in curves.items():
            for steps, s in c:
                w.writerow([m, d, steps, s])
    summary = {
        "args": vars(args),
        "collected_success": collected,
        "dataset_steps": sizes,
        "dataset_episodes": episodes or {},
        "online_success": online_success,
        "final": {f"{m}/{d}": v for (m, d), v in final.items()},
        "timings_s": timings,
        "wall_s": wall,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    online = online_success if "online" in collected else None
    plot(curves, online, out / "batch_rl.png")
    return header, table, summary


if __name__ == "__main__":
    main()
