"""Why does a policy stop without a grasp?  Its critic's scores at the last step of each episode.

``close_anatomy.py`` sorts failed episodes by what the fingers did; this asks what the critic
thought when the policy stopped. It runs a saved ``Q2Opt`` model (deterministic CEM, as tested)
on ``learn_bingrasp.py``'s unseen-object test episodes (reset seeds model seed + 2, ...;
``--split train``: the same seeds on the train objects) and, at
the state before each episode's last action, scores with the acting critic
(``policy.score_actions``: ψ, the value CEM maximises):

- the action taken;
- the same action without the stop (terminate off);
- the best of ``--candidates`` random actions that do not stop (uniform moves, gripper open or
  closed at random, terminate off): what a wider search over continuing could have found.

Episodes are grouped by outcome and by what the gripper was doing when the policy stopped:

- ``close and stop``: the last action closes the open gripper and stops in the same step;
- ``stop closed on nothing``: the gripper had already closed and the measured closure says
  empty (the state shows it: its closure is above ``EMPTY_CLOSURE``);
- ``stop holding``: closed on something (measured closure below it), stopped;
- ``stop open``: stopped with the gripper open, without closing.

Per group it prints the count, the mean ψ of each of the three, the share of last states where
some continuing action scores above the stop (a stop that CEM chose over a continuation its own
critic rates higher: the search) against the share where the critic rates every continuation
found below stopping (the values), and the AUC of the stop's ψ for the group's successes
against its failures.

``--look-first`` also runs each model on the same episodes with :class:`LookBeforeStop`: a close
and a stop in one action becomes the close alone, so that the policy decides after seeing its
finger encoders. ``--move-first [MIN_MOVE]`` runs them with :class:`MoveBeforeClose`: a close
that also moves the gripper is deferred, the move made with the gripper open, so that the close
is judged from the view where it would happen; ``--close-in-place [MIN_MOVE]`` with
:class:`CloseInPlace`: such a close is made either in place or as the move alone, whichever the
critic rates higher. ``--replay PKL`` (the run's replay buffer: ``learn_bingrasp.py
--keep-replay``, or a resumable checkpoint's) scores the terminal transitions of each group in
it the same way (mean reward, mean ψ, AUC) on what the critic was trained on; ``--replay-ages``
bins them by how long ago they entered it. A critic calibrated and separating there but not on
fresh episodes has memorised its own grasps.

    python benchmarks/stop_probe.py runs/.../q2f/model.zip [more models] --episodes 100
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym.envs.bin_grasp import close_in_place
from q2opt.evaluation import EMPTY_CLOSURE, GRIPPER_DIM, TERMINATE_DIM
from sb3_q2opt import Q2Opt
from sb3_q2opt.rollout import Episode, run_episodes

GROUPS = ("close and stop", "stop closed on nothing", "stop holding", "stop open", "no stop")


def stop_group(state: np.ndarray, action: np.ndarray) -> str:
    """What the gripper was doing when a policy took ``action`` in a state whose gripper state
    is ``state`` (command, measured closure, ...): see the module docstring; ``no stop`` when
    the action does not terminate."""
    action = np.asarray(action)
    if action[TERMINATE_DIM] <= 0:
        return "no stop"
    command, closure = np.asarray(state)[:2]
    if command <= 0.5:  # open before the action
        return "close and stop" if action[GRIPPER_DIM] > 0 else "stop open"
    return "stop closed on nothing" if closure > EMPTY_CLOSURE else "stop holding"


def last_state_group(episode: Episode) -> str:
    """:func:`stop_group` of ``episode``'s last action (``no stop``: the step budget ended it)."""
    return stop_group(episode.observations[-2]["state"], episode.actions[-1])


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """ROC AUC of scores of positives against negatives (ties count half; nan if one is empty)."""
    pos, neg = np.asarray(positive, float), np.asarray(negative, float)
    if not len(pos) or not len(neg):
        return float("nan")
    return float(np.mean((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None])))


class LookBeforeStop:
    """A policy's own actions, except that a close and a stop in the same action from an open
    gripper becomes the close alone: the policy then sees its finger encoders on the next step
    and decides (stop, or re-open and try again). A probe of what the one-step grasp costs."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic=True):
        action, state = self.policy.predict(
            obs, state=state, episode_start=episode_start, deterministic=deterministic
        )
        if stop_group(np.asarray(obs["state"]), np.asarray(action)) == "close and stop":
            action = np.array(action, dtype=np.float32, copy=True)
            action[TERMINATE_DIM] = -1.0
        return action, state


class MoveBeforeClose:
    """A policy's own actions, except that a close from an open gripper that also moves it (any
    of the four motion dims beyond ``min_move`` of its full step) becomes the move alone, the
    gripper kept open and no stop: the policy then judges the close from the view where it would
    close (results.md 1i-1j: critics rank "close here" from a view better than a move-and-close
    from the view before it). At most ``max_defers`` closes per episode are deferred, so a
    policy that keeps moving still closes. A probe of what judging the move costs.

    :param policy: anything with SB3's ``predict``
    :param min_move: largest motion dim (in units of the full step) that still closes as chosen
    :param max_defers: deferred closes per episode (``episode_start`` starts the count again)
    """

    def __init__(self, policy: Any, min_move: float = 0.1, max_defers: int = 3) -> None:
        self.policy, self.min_move, self.max_defers = policy, float(min_move), int(max_defers)
        self.defers = 0  # in this episode
        self.deferred = 0  # in all episodes

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic=True):
        if episode_start is not None and np.any(episode_start):
            self.defers = 0
        action, state = self.policy.predict(
            obs, state=state, episode_start=episode_start, deterministic=deterministic
        )
        options = close_in_place(obs, action, self.min_move)
        if self.defers < self.max_defers and options is not None:
            action = options[0]  # the move alone
            self.defers += 1
            self.deferred += 1
        return action, state


class CloseInPlace:
    """A policy's own actions, except that a close from an open gripper that also moves it
    becomes whichever the acting critic rates higher (``policy.score_actions``): the same move
    with the gripper open and no stop, or the close made where the gripper is (no motion, the
    stop as chosen). The close is then judged from the view it is made in, as the script's closes
    in the warm start are (results.md 1i: critics rank "close here" better than a move's
    landing). A probe of what judging the move costs.

    :param model: a ``Q2Opt`` model (``predict`` and ``policy.score_actions``)
    :param min_move: largest motion dim (in units of the full step) that still closes as chosen
    """

    def __init__(self, model: Any, min_move: float = 0.1) -> None:
        self.model, self.min_move = model, float(min_move)
        self.in_place = self.moved = 0  # moving closes replaced, by what replaced them

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic=True):
        action, state = self.model.predict(
            obs, state=state, episode_start=episode_start, deterministic=deterministic
        )
        options = close_in_place(obs, action, self.min_move)
        if options is not None:
            pick = int(np.argmax(self.model.policy.score_actions(obs, options)))
            action = options[pick]
            self.in_place += pick
            self.moved += 1 - pick
        return action, state


def continuing_candidates(
    action: np.ndarray, space: gym.spaces.Box, n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` random actions in ``space`` that do not stop (gripper open or closed at random),
    after the taken ``action`` with its stop turned off: (n + 1, A)."""
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    random = rng.uniform(low, high, size=(n, len(low))).astype(np.float32)
    random[:, GRIPPER_DIM] = np.where(rng.random(n) < 0.5, high[GRIPPER_DIM], low[GRIPPER_DIM])
    same = np.array(action, dtype=np.float32, copy=True)[None]
    out = np.concatenate([same, random])
    out[:, TERMINATE_DIM] = low[TERMINATE_DIM]
    return out


def probe(model: Any, episodes: list[Episode], candidates: int, seed: int = 0) -> list[dict]:
    """One row per episode: outcome, group, ψ of the stop, of the same move without it, and of
    the best continuing candidate."""
    rng = np.random.default_rng(seed)
    rows = []
    for ep in episodes:
        group = last_state_group(ep)
        obs, action = ep.observations[-2], np.asarray(ep.actions[-1], dtype=np.float32)
        cont = continuing_candidates(action, model.action_space, candidates, rng)
        scores = model.policy.score_actions(obs, np.concatenate([action[None], cont]))
        rows.append(
            {
                "seed": ep.seed,
                "success": bool(ep.infos[-1].get("is_success", False)),
                "group": group,
                "length": len(ep),
                "psi_taken": float(scores[0]),
                "psi_same_no_stop": float(scores[1]),
                "psi_best_continue": float(scores[1:].max()),
            }
        )
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Per group and outcome (success, failure, then both: "all", with the group's success
    rate, against which the mean ψ of the stop taken is the critic's calibration): count, mean ψ
    of the three, share where continuing scores higher."""
    out = []
    for group in GROUPS:
        for outcome in ("success", "failure", "all"):
            sel = [r for r in rows if r["group"] == group and _is(outcome, r)]
            if not sel:
                continue
            better = [r["psi_best_continue"] > r["psi_taken"] for r in sel]
            out.append(
                {
                    "outcome": outcome,
                    "group": group,
                    "episodes": len(sel),
                    "success": float(np.mean([r["success"] for r in sel])),
                    "psi_taken": float(np.mean([r["psi_taken"] for r in sel])),
                    "psi_same_no_stop": float(np.mean([r["psi_same_no_stop"] for r in sel])),
                    "psi_best_continue": float(np.mean([r["psi_best_continue"] for r in sel])),
                    "continue_scores_higher": float(np.mean(better)),
                    "auc": auc(
                        [r["psi_taken"] for r in sel if r["success"]],
                        [r["psi_taken"] for r in sel if not r["success"]],
                    ),
                }
            )
    return out


def replay_calibration(
    model: Any, buffer: Any, rows: int = 600, ages: list[int] | None = None
) -> list[dict]:
    """The same question on what the critic was trained on: terminal transitions of each
    :func:`stop_group` in an SB3 Dict replay ``buffer``, their mean reward, the acting critic's
    mean ψ of the action taken, and the AUC of ψ for rewarded against unrewarded ones.

    :param rows: at most this many per group and age bin, the newest of it
    :param ages: bin edges in transitions back from the newest, e.g. ``[1300, 5000]``: the
        newest 1300, the 3700 before them, then everything older (None: one bin, the whole replay)
    """
    n = buffer.buffer_size if buffer.full else buffer.pos
    start = buffer.pos if buffer.full else 0  # the oldest transition's row
    age = (start - 1 - np.arange(n)) % n if n else np.zeros(0, int)  # 0: the newest
    terminal = np.flatnonzero(buffer.dones[:n, 0] > 0.5)
    terminal = terminal[np.argsort(-age[terminal], kind="stable")]  # oldest first
    states, actions = buffer.observations["state"][:, 0], buffer.actions[:, 0]
    groups = np.array([stop_group(states[i], actions[i]) for i in terminal])
    edges = [0, *sorted(ages or []), n + 1]
    out = []
    for group in GROUPS:
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            in_bin = terminal[(groups == group) & (age[terminal] >= lo) & (age[terminal] < hi)]
            sel = in_bin[-rows:]
            if not len(sel):
                continue
            psi = np.concatenate(
                [
                    model.policy.score_actions(
                        {k: v[sel[i : i + 64], 0] for k, v in buffer.observations.items()},
                        actions[sel[i : i + 64], None],
                    )[:, 0]
                    for i in range(0, len(sel), 64)
                ]
            )
            rewards = buffer.rewards[sel, 0]
            won = rewards > 0.5
            out.append(
                {
                    "group": group,
                    "ages": f"{lo}-{min(hi, n)}" if ages else "all",
                    "in_replay": len(in_bin),
                    "scored": len(sel),
                    "reward": float(rewards.mean()),
                    "psi_taken": float(psi.mean()),
                    "auc": auc(psi[won], psi[~won]),
                }
            )
    return out


def against_own(rows: list[dict], episodes: list[Episode]) -> str:
    """How ``episodes`` (the same reset seeds, acted otherwise) compare with the model's own
    ``rows``: success, episodes gained and lost, mean length against the own, and how many ran
    out of steps."""
    won = [bool(e.infos[-1].get("is_success", False)) for e in episodes]
    own = [r["success"] for r in rows]
    gained = sum(w and not o for w, o in zip(won, own, strict=True))
    lost = sum(o and not w for w, o in zip(won, own, strict=True))
    out_of_steps = sum(last_state_group(e) == "no stop" for e in episodes)
    return (
        f"success {np.mean(won):.2f} on the same episodes (+{gained} / -{lost}), "
        f"{np.mean([len(e) for e in episodes]):.1f} steps "
        f"(own: {np.mean([r['length'] for r in rows]):.1f}), {out_of_steps} out of steps"
    )


def _num(x: float) -> str:
    return "–" if np.isnan(x) else f"{x:.2f}"  # an AUC of one outcome only


def _is(outcome: str, row: dict) -> bool:
    return outcome == "all" or outcome == ("success" if row["success"] else "failure")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", type=Path, help="saved Q2Opt models (.zip)")
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--obs-mode", default="rgb_wrist_proprio")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument(
        "--split", default="test", choices=["train", "test"], help="objects (default: unseen)"
    )
    parser.add_argument("--candidates", type=int, default=512, help="random continuing actions")
    parser.add_argument(
        "--look-first",
        action="store_true",
        help="also run each model on the same episodes never closing and stopping in one "
        "action (LookBeforeStop)",
    )
    for flag, what in (
        ("--move-first", "deferring it to the next step (MoveBeforeClose)"),
        (
            "--close-in-place",
            "making it either in place or as the move alone, whichever the critic rates higher "
            "(CloseInPlace)",
        ),
    ):
        parser.add_argument(
            flag,
            type=float,
            nargs="?",
            const=0.1,
            default=None,
            metavar="MIN_MOVE",
            help="also run each model on the same episodes, a close that moves the gripper by "
            f"more than MIN_MOVE of a full step (default 0.1) {what}",
        )
    parser.add_argument("--max-defers", type=int, default=3, help="per episode, --move-first")
    parser.add_argument(
        "--replay",
        type=Path,
        default=None,
        help="a replay buffer .pkl of the (one) model's run (learn_bingrasp --checkpoint-freq "
        "saves one): the same scores on the terminal transitions it was trained on",
    )
    parser.add_argument("--replay-rows", type=int, default=600, help="newest per group and age bin")
    parser.add_argument(
        "--replay-ages",
        type=int,
        nargs="+",
        default=None,
        help="age bins' edges, in transitions back from the newest (e.g. 1300 5000 20000)",
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--csv", type=Path, default=None, help="one row per episode and model")
    args = parser.parse_args(argv)
    for path in args.models:
        if not path.is_file():
            parser.error(f"no such model: {path}")
    if args.replay is not None and (len(args.models) != 1 or not args.replay.is_file()):
        parser.error("--replay needs one model and an existing buffer .pkl")
    if args.episodes < 1 or args.candidates < 1:
        parser.error("--episodes and --candidates must be at least 1")
    torch.set_num_threads(args.threads)
    env = gym.make(
        args.env, image_size=args.image_size, obs_mode=args.obs_mode, object_split=args.split
    )
    all_rows = []
    for path in args.models:
        model = Q2Opt.load(path, device="cpu")
        seed = (model.seed or 0) + 2
        seeds = range(seed, seed + args.episodes)
        episodes = run_episodes(env, model, args.episodes, seeds=seeds, record_observations=True)
        rows = probe(model, episodes, args.candidates)
        success = np.mean([r["success"] for r in rows])
        print(f"{path} ({model.num_timesteps} env steps): success {success:.2f}")
        print(
            "group | outcome | episodes | success | ψ taken | ψ same move, no stop "
            "| ψ best continuing | continuing scores higher | AUC of ψ taken"
        )
        for s in summary(rows):
            print(
                f"{s['group']} | {s['outcome']} | {s['episodes']} | {s['success']:.2f} | "
                f"{s['psi_taken']:.3f} | "
                f"{s['psi_same_no_stop']:.3f} | {s['psi_best_continue']:.3f} | "
                f"{s['continue_scores_higher']:.2f} | {_num(s['auc'])}",
                flush=True,
            )
        all_rows += [{"model": str(path), **r} for r in rows]
        if args.look_first:
            looked = run_episodes(
                env, LookBeforeStop(model), args.episodes, seeds=seeds, record_observations=True
            )
            print(f"look before stopping (LookBeforeStop): {against_own(rows, looked)}", flush=True)
            for r in summary(probe(model, looked, args.candidates)):
                if r["outcome"] == "all":
                    print(
                        f"  looked: {r['group']} | {r['episodes']} | success {r['success']:.2f} "
                        f"| ψ taken {r['psi_taken']:.3f} | AUC {_num(r['auc'])}",
                        flush=True,
                    )
        wrappers = []  # (csv tag, what it printed as, the wrapper, its own counts)
        if args.move_first is not None:
            wrappers.append(
                (
                    "move-first",
                    f"move before closing (MoveBeforeClose, min move {args.move_first}, at most "
                    f"{args.max_defers} per episode)",
                    MoveBeforeClose(model, args.move_first, args.max_defers),
                    lambda w: f"{w.deferred} closes deferred",
                )
            )
        if args.close_in_place is not None:
            wrappers.append(
                (
                    "close-in-place",
                    f"close in place (CloseInPlace, min move {args.close_in_place})",
                    CloseInPlace(model, args.close_in_place),
                    lambda w: (
                        f"moving closes made in place {w.in_place}, as the move alone {w.moved}"
                    ),
                )
            )
        for tag, label, wrapper, counts in wrappers:
            acted = run_episodes(env, wrapper, args.episodes, seeds=seeds, record_observations=True)
            print(f"{label}: {against_own(rows, acted)}; {counts(wrapper)}", flush=True)
            all_rows += [
                {"model": f"{path} [{tag}]", **r} for r in probe(model, acted, args.candidates)
            ]
        if args.replay:
            from stable_baselines3.common.save_util import load_from_pkl

            print(f"{args.replay}: its newest terminal transitions, scored by the same critic")
            print(
                "group | transitions back from the newest | in replay | scored | mean reward "
                "| ψ taken | AUC of ψ taken"
            )
            buffer = load_from_pkl(args.replay)
            for r in replay_calibration(model, buffer, args.replay_rows, args.replay_ages):
                print(
                    f"{r['group']} | {r['ages']} | {r['in_replay']} | {r['scored']} | "
                    f"{r['reward']:.3f} | "
                    f"{r['psi_taken']:.3f} | {_num(r['auc'])}",
                    flush=True,
                )
    env.close()
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(all_rows[0]))
            w.writeheader()
            w.writerows(all_rows)


if __name__ == "__main__":
    main()
