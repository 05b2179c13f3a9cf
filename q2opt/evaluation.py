"""Success rates, periodic evaluation to a csv, learning-curve plots: what ``q2opt`` and the
benchmarks share.

Every evaluation runs :func:`sb3_q2opt.rollout.run_episodes` on a plain Gymnasium env (not a
VecEnv) with explicit reset seeds ``seed, seed + 1, ...``, so that two policies evaluated with the
same seed see the same episodes (the learned model and the scripted baseline, the final model and
a checkpoint).
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EventCallback

from sb3_q2opt.protocol import make_named_policy
from sb3_q2opt.rollout import Episode, run_episodes

__all__ = [
    "EVAL_CSV_FIELDS",
    "acting_through",
    "EvalCsvCallback",
    "evaluate",
    "mean_return",
    "plot_learning_curve",
    "regrasp_after_empty_close",
    "reports_success",
    "result_line",
    "scripted_success",
    "success_rate",
]

#: Columns of ``eval.csv``.
EVAL_CSV_FIELDS = ("timesteps", "success_rate", "mean_reward", "episodes", "wall_s")


def success_rate(episodes: Sequence[Episode]) -> float:
    """Fraction of ``episodes`` that end with ``info["is_success"]`` True (nan for none).

    :param episodes: finished episodes (an episode whose env never reports success counts as a
        failure)
    """
    if not episodes:
        return float("nan")
    return float(np.mean([bool(ep.success) for ep in episodes]))


def mean_return(episodes: Sequence[Episode]) -> float:
    """Mean undiscounted return of ``episodes`` (nan for none)."""
    if not episodes:
        return float("nan")
    return float(np.mean([ep.total_reward for ep in episodes]))


def reports_success(episodes: Sequence[Episode]) -> bool:
    """Whether the env reported ``info["is_success"]`` at the end of any of ``episodes``."""
    return any(ep.success is not None for ep in episodes)


def result_line(episodes: Sequence[Episode]) -> str:
    """An evaluation in words: ``success rate 0.620 over 50 episodes``, or for an env that
    reports no ``info["is_success"]`` (Pendulum, say), where a success rate would read 0 whatever
    the policy does, ``mean return -152.3 ± 12.1 over 50 episodes (...)``."""
    n = len(episodes)
    if reports_success(episodes) or not episodes:
        return f"success rate {success_rate(episodes):.3f} over {n} episodes"
    returns = np.array([ep.total_reward for ep in episodes], dtype=float)
    return (
        f"mean return {returns.mean():.1f} ± {returns.std():.1f} over {n} episodes "
        "(the env reports no info['is_success'])"
    )


#: BinGrasp's gripper action dimension (``> 0`` closes) and the closure that means "closed on
#: nothing" (``info["finger_closure"]``; holding an object leaves it well below, see docs/env.md).
GRIPPER_DIM, EMPTY_CLOSURE = 4, 0.95
#: BinGrasp's terminate action dimension (``> 0`` ends the episode; an episode whose last action
#: is not a stop used up its step budget).
TERMINATE_DIM = 5


def regrasp_after_empty_close(episodes: Sequence[Episode]) -> tuple[float, float]:
    """How often a policy that closed on nothing re-opens and tries again (BinGrasp's layout).

    An episode *closes on nothing* when a close command before its last step leaves the fingers
    closed (``info["finger_closure"] > EMPTY_CLOSURE``); it *re-grasps* when a later step opens
    the gripper again.

    :param episodes: finished BinGrasp episodes
    :return: (share of episodes that closed on nothing, share of those that re-opened; nan when
        none closed on nothing)
    """
    empty = regrasped = 0
    for ep in episodes:
        close = np.asarray(ep.actions)[:, GRIPPER_DIM] > 0
        closure = [info.get("finger_closure", 0.0) for info in ep.infos[1:]]
        misses = [t for t in range(len(ep) - 1) if close[t] and closure[t] > EMPTY_CLOSURE]
        if misses:
            empty += 1
            regrasped += bool((~close[misses[0] + 1 :]).any())
    n = len(episodes)
    return (empty / n if n else float("nan")), (regrasped / empty if empty else float("nan"))


@contextmanager
def acting_through(model: Any, critic: str) -> Iterator[Any]:
    """Inside the block, a ``Q2Opt`` model's policy acts through ``critic`` — "online" (θ) or
    "average" (θ̄1) — and afterwards through the network it acted with before.

        with acting_through(model, "online"):
            episodes = evaluate(model, env, 100, seed=2)

    :param model: a ``Q2Opt`` model
    :param critic: "online" or "average"
    :raises ValueError: another name (from :class:`~sb3_q2opt.selector.CEMConfig`)
    """
    saved = model.policy.cem_config
    model.policy.cem_config = replace(saved, acting_critic=critic)
    try:
        yield model
    finally:
        model.policy.cem_config = saved


def evaluate(
    policy: Any,
    env: gym.Env,
    episodes: int,
    seed: int | None = None,
    *,
    deterministic: bool = True,
    on_episode: Callable[[Episode], None] | None = None,
) -> list[Episode]:
    """``episodes`` episodes of ``policy`` on ``env`` with reset seeds ``seed, seed + 1, ...``.

    :param policy: a predictor (SB3's ``predict``: a model takes the env's raw observations; a
        ``Q2Opt`` model that acts with the env's ``action_alternatives`` takes this env's)
    :param env: a single Gymnasium env
    :param episodes: number of episodes
    :param seed: first reset seed (None: unseeded)
    :param deterministic: passed to ``policy.predict``
    :param on_episode: called with each finished episode
    :return: the episodes
    """
    bind = getattr(policy, "bind_alternatives", None)
    if callable(bind):  # a Q2Opt model that acts with the env's action_alternatives rule
        bind(env)
    seeds = None if seed is None else range(seed, seed + episodes)
    return run_episodes(
        env, policy, episodes, seeds=seeds, deterministic=deterministic, on_episode=on_episode
    )


def scripted_success(
    env: gym.Env,
    episodes: int,
    seed: int,
    *,
    on_episode: Callable[[Episode], None] | None = None,
) -> float | None:
    """Success rate of the env's ``"scripted"`` controller (:mod:`sb3_q2opt.protocol`) on the
    episodes that :func:`evaluate` with the same ``seed`` runs; None when the env offers none.

    :param env: a single Gymnasium env
    :param episodes: number of episodes
    :param seed: first reset seed, also the controller's seed
    :param on_episode: called with each finished episode
    """
    try:
        policy = make_named_policy(env, "scripted", seed)
    except KeyError:
        return None
    return success_rate(evaluate(policy, env, episodes, seed, on_episode=on_episode))


class EvalCsvCallback(EventCallback):
    """Every ``eval_freq`` calls of ``on_step``: deterministic episodes on ``eval_env``, one row of
    :data:`EVAL_CSV_FIELDS` appended to :attr:`rows` and the whole csv rewritten.

    Each evaluation runs the same episodes (reset seeds ``seed, seed + 1, ...``). After each one
    ``callback_after_eval`` runs (its ``parent`` is this callback: it reads ``parent.rows[-1]``).

    :param eval_env: a single Gymnasium env (the model's ``predict`` takes its raw observations)
    :param csv_path: the csv file (rewritten after every row)
    :param eval_freq: ``on_step`` calls between evaluations (one call per ``VecEnv`` step: divide
        env steps by ``n_envs``); 0: only :meth:`add_row`
    :param n_eval_episodes: episodes per evaluation
    :param seed: first reset seed of every evaluation (None: unseeded)
    :param callback_after_eval: an SB3 callback run after each evaluation
    :param write: called with a one-line summary of each evaluation (None: silent)
    :param wall_before: seconds added to each row's ``wall_s`` (a resumed run: the wall-clock
        time of its earlier parts, so that the column counts from the run's start)
    """

    def __init__(
        self,
        eval_env: gym.Env,
        csv_path: str | Path,
        *,
        eval_freq: int,
        n_eval_episodes: int,
        seed: int | None = None,
        callback_after_eval: BaseCallback | None = None,
        write: Callable[[str], None] | None = None,
        wall_before: float = 0.0,
    ) -> None:
        super().__init__(callback_after_eval)
        self.eval_env = eval_env
        self.path = Path(csv_path)
        self.wall_before = float(wall_before)
        self.eval_freq = int(eval_freq)
        self.n_eval_episodes = int(n_eval_episodes)
        self.seed = seed
        self.write = write
        self.rows: list[dict[str, float]] = []
        self.start = time.time()

    def _on_training_start(self) -> None:
        self.start = time.time()
        super()._on_training_start()

    def _on_step(self) -> bool:
        if self.eval_freq <= 0 or self.n_calls % self.eval_freq != 0:
            return True
        episodes = evaluate(self.model, self.eval_env, self.n_eval_episodes, self.seed)
        row = self.add_row(
            success_rate(episodes),
            mean_return(episodes),
            len(episodes),
        )
        if self.write is not None:
            measure = (
                f"success {row['success_rate']:.2f}"
                if reports_success(episodes)
                else f"mean return {row['mean_reward']:.1f}"
            )
            self.write(
                f"q2opt eval at {row['timesteps']} env steps: {measure} "
                f"over {row['episodes']} episodes"
            )
        return self._on_event()

    def add_row(self, success: float, mean_reward: float, episodes: int) -> dict[str, float]:
        """Append a row at the model's current ``num_timesteps`` and rewrite the csv.

        :param success: the evaluation's success rate
        :param mean_reward: its mean undiscounted return (nan: not measured)
        :param episodes: its number of episodes
        :return: the row
        """
        row = {
            "timesteps": int(getattr(getattr(self, "model", None), "num_timesteps", 0)),
            "success_rate": float(success),
            "mean_reward": float(mean_reward),
            "episodes": int(episodes),
            "wall_s": round(self.wall_before + time.time() - self.start, 1),
        }
        self.rows.append(row)
        with self.path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(EVAL_CSV_FIELDS))
            writer.writeheader()
            writer.writerows(self.rows)
        return row


def plot_learning_curve(
    csv_path: str | Path,
    png_path: str | Path,
    title: str,
    baseline: float | None = None,
    metric: str = "success_rate",
    ensemble: tuple[str, float] | None = None,
) -> None:
    """Plot evaluation success rate (or mean return) against environment steps from an
    ``eval.csv``.

    :param csv_path: a csv with :data:`EVAL_CSV_FIELDS`
    :param png_path: the image to write
    :param title: the plot's title
    :param baseline: a horizontal line (the scripted policy's success rate), or None
    :param metric: ``"success_rate"`` or ``"mean_reward"`` (for envs that report no success)
    :param ensemble: (label, value) of a final policy scored beside the last model (``q2opt
        train``'s snapshot ensemble), drawn at the last step, or None
    """
    if metric not in ("success_rate", "mean_reward"):
        raise ValueError(f"metric must be 'success_rate' or 'mean_reward', got {metric!r}")
    # lazily: matplotlib takes about a second to import and only the plot needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with Path(csv_path).open() as fh:
        rows = list(csv.DictReader(fh))
    xs = [int(r["timesteps"]) for r in rows]
    ys = [float(r[metric]) for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    final = None
    if len(rows) >= 2 and xs[-1] == xs[-2]:  # q2opt train's final evaluation, on more episodes
        final = (xs.pop(), ys.pop(), rows[-1]["episodes"])
    ax.plot(xs, ys, marker="o", label="evaluation (deterministic CEM)")
    if final is not None:
        ax.plot(final[0], final[1], marker="*", ms=11, ls="", label=f"final ({final[2]} episodes)")
    if ensemble is not None and xs:
        x = final[0] if final is not None else xs[-1]
        ax.plot(x, ensemble[1], marker="P", ms=10, ls="", color="tab:red", label=ensemble[0])
    if baseline is not None:
        ax.axhline(baseline, color="gray", ls="--", label=f"scripted policy ({baseline:.0%})")
    ax.set_xlabel("environment steps")
    if metric == "success_rate":
        ax.set_ylabel("grasp success rate")
        ax.set_ylim(-0.02, 1.02)
    else:
        ax.set_ylabel("mean return")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
