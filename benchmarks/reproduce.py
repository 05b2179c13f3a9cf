"""The paper's simulated results (Q2-Opt, section "Results") reproduced at CPU scale.

One command per experiment; every training run or evaluation is a job with its own folder under
``--out``, run as its own process (``--jobs`` at a time) and skipped when its results exist, so an
interrupted command, or the same command days later with more seeds, continues where it stopped:

    python benchmarks/reproduce.py variants --seeds 0 1 2 --out runs/repro --jobs 2
    python benchmarks/reproduce.py risk     --seeds 0 1   --out runs/repro --jobs 2
    python benchmarks/reproduce.py safety   --seeds 0 1   --out runs/repro --jobs 2
    python benchmarks/reproduce.py batch_rl --seeds 0 1   --out runs/repro --jobs 2
    python benchmarks/reproduce.py plot                   --out runs/repro
    python benchmarks/reproduce.py adopt RUN_DIR ...      --out runs/repro   # runs made by hand
    python benchmarks/reproduce.py export --to DIR        --out runs/repro   # results, no models
    python benchmarks/reproduce.py variants --seeds 0 1 --quick   # tiny budget: runs/repro_quick

The runs use ``q2opt train``'s recipe (q2opt/recipe.py): the wrist view, ``RECIPE``'s settings
(with ``RECIPE_BY_VARIANT``'s in place: QT-Opt at Adam 3e-4; batch_rl's offline methods keep
``RECIPE``'s), and a warm start, 2000 scripted episodes (20% random steps) that the first job
records into ``<out>/datasets`` and every training run starts its replay with (1000 offline
gradient steps, then no scripted hand-over). ``--pretrain-episodes 0`` turns it off,
``--pretrain DATASET`` uses a dataset of yours instead.

``--quick`` is a budget that checks the pipeline in about ten CPU-seconds a run (40 px, a warm
start of 3 episodes and 5 offline steps, 60 env steps, 2 test episodes, 2 objects x 2 attempts
x 1 round, batch_rl.py --quick, and three of the eight distortions unless ``--risks`` names
them): its numbers mean nothing.

Experiments (``docs/reproduction.md`` has the paper's claims and numbers beside each):

- ``variants``: QT-Opt, Q2R-Opt, Q2F-Opt trained online (``benchmarks/learn_bingrasp.py``, one
  process per variant and seed), each final model scored on ``--test-episodes`` unseen-object
  episodes; curves of success against env steps and against episodes added to the buffer.
- ``risk``: Q2F-Opt trained with each distortion (``--risks``; neutral is the ``variants`` run
  itself), and, as a second table, each seed's neutral Q2F-Opt evaluated under each distortion at
  acting time only (``Q2Opt.load(path, risk=spec)``).
- ``safety``: every policy of ``risk`` (plus QT-Opt, Q2R-Opt and the scripted policy) under the
  paper's protocol, grasping without replacement (6 objects, 6 attempts, 5 rounds), counting
  ``info["high_force_contacts"]`` and ``info["max_contact_force"]``. Trains what is missing.
- ``batch_rl``: ``benchmarks/batch_rl.py`` once per seed (three datasets x three methods,
  10 000 offline gradient steps each). Its replay data is the replay of the ``variants``
  QT-Opt run of the same seed and ``--out`` (as the paper's is its online QT-Opt run's), which
  keeps its replay for this (``learn_bingrasp.py --keep-replay``): run ``variants`` first.
- ``plot``: every table (markdown) and plot (png) from the saved csvs alone, no model needed.
- ``export``: a copy of the results without models, replays or datasets, with this machine's
  paths made relative (:func:`export`), to share or to keep in a repository.
- ``adopt``: finished ``learn_bingrasp.py`` runs made by hand with the ``--out``'s settings join
  it as its training jobs of their variant and seed (:func:`adopt` checks the settings).

Rows are mean ± std over seeds (sample std) with a 95% confidence interval from Student's t over
seeds, mean ± t(0.975, n - 1) · std / sqrt(n): with 2-3 seeds it is wide, and that is the point.

Layout of ``--out``: ``settings.json`` (one ``--out`` holds one set of settings; the recipe of
its runs), ``jobs.csv`` (every finished job's wall clock), ``datasets/`` (the warm start's
Minari dataset) and ``warm_start/dataset.json`` (what it holds), ``train/<run>/seed<S>/``
(learn_bingrasp's folder: ``result.csv``, ``<run>/eval.csv``, ``<run>/model.zip``, ...),
``acting/seed<S>/<distortion>.csv`` and ``safety/seed<S>/<policy>.csv`` (one row per episode),
``batch_rl/seed<S>/`` (batch_rl.py's folder), ``tables/*.md``, ``plots/*.png``, ``report.md``.
Each job folder has ``job.json`` (what it runs; ``reproduce.py _worker <folder>`` runs it by
hand) and ``log.txt``. A training job interrupted halfway continues from its last checkpoint
(learn_bingrasp.py ``--resume``: one every tenth of the run, with the replay buffer); other jobs
interrupted halfway restart from their beginning. A training job
evaluates its model at once under the safety protocol (and the neutral Q2F-Opt under the
acting-time distortions), so an ``--out`` copied without its models resumes elsewhere
(:func:`follow_ups`).
"""

from __future__ import annotations

import argparse
import ast
import csv
import inspect
import json
import math
import os
import re
import runpy
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

#: The settings of the CPU recipe (q2opt/recipe.py, docs/results.md), as learn_bingrasp.py's
#: ``--set KEY=VALUE`` strings (the first three are Q2Opt's defaults, pinned so that a change of
#: defaults does not change an ``--out``'s runs); ``--set`` adds to it or overrides it. With the
#: warm start come its own settings (no scripted hand-over); Q2Opt's defaults do the rest.
RECIPE: dict[str, str] = {
    "kappa": "1.0",
    "learning_rate": "0.001",
    "target_lag": "100",
    "random_binary_probs": "(0.5,0.05)",
    "exploration_epsilon": "0.2",
    "exploration_mix": "0.2",
}

#: Per variant, the RECIPE values that are its own (q2opt/recipe.py's ``variant_settings``):
#: QT-Opt learns at Adam 3e-4 (docs/results.md 1ag). A key that ``--set`` names is the user's for
#: every variant. An ``--out`` made before this keeps its runs' settings (settings.json).
RECIPE_BY_VARIANT: dict[str, dict[str, str]] = {"qtopt": {"learning_rate": "0.0003"}}

#: The budget of the real runs (each a default of a flag) and of ``--quick`` (tiny: the pipeline,
#: not the numbers). learn_bingrasp's default CNN trunks need images of at least 36 px.
BUDGET: dict[str, dict[str, Any]] = {
    "real": {
        "timesteps": 50_000,
        "image_size": 64,
        "eval_freq": 2500,
        "eval_episodes": 20,
        "test_episodes": 100,
        "objects": 6,
        "attempts": 6,
        "rounds": 5,
        "episodes": 2000,  # batch_rl: episodes per collected dataset
        # batch_rl: offline steps per method: as many as the 10k protocol's online runs make,
        # which reach the plateau of the 50k runs (docs/results.md 1o)
        "gradient_steps": 10_000,
        "set": [],
        "risks": None,  # RISKS
        "pretrain_episodes": None,  # the recipe's warm start (q2opt/recipe.py): 2000 episodes
        "pretrain_steps": None,  # and its 1000 offline gradient steps
    },
    "quick": {
        "timesteps": 60,
        "image_size": 40,
        "eval_freq": 30,
        "eval_episodes": 1,
        "test_episodes": 2,
        "objects": 2,
        "attempts": 2,
        "rounds": 1,
        "episodes": None,  # batch_rl: its own --quick sizes
        "gradient_steps": None,
        "set": ["exploration_steps=30", "learning_starts=20", "batch_size=8", "buffer_size=500"],
        "risks": ("neutral", "cvar(0.4)", "wang(0.75)"),  # one averse, one seeking
        "pretrain_episodes": 3,
        "pretrain_steps": 5,
    },
}

EXPERIMENTS = ("variants", "risk", "safety", "batch_rl")
VARIANTS = ("qtopt", "q2r", "q2f")
#: Experiment 2's distortions, in the order of the paper's Table sim_success (Norm(3) is only in
#: its real-robot table).
RISKS = (
    "neutral",
    "wang(0.75)",
    "cpw(0.71)",
    "cvar(0.25)",
    "cvar(0.4)",
    "wang(-0.75)",
    "pow(-2)",
    "norm(3)",
)
ENV_ID = "BinGrasp-v1"
OBS_MODES = ("rgb_proprio", "rgb", "rgb_wrist_proprio")
#: Seed of the first round of the safety protocol: the same bins for every policy and seed.
SAFETY_SEED = 30_000
HERE = Path(__file__).resolve().parent
ROOT = HERE.parent  # the repository
LEARN = HERE / "learn_bingrasp.py"
CHECKPOINT_TEST = HERE / "checkpoint_test.py"
BATCH = HERE / "batch_rl.py"

#: Paper, Table sim_success: (success, std, median) over five sim runs.
PAPER_SIM: dict[str, tuple[float, float, float]] = {
    "qtopt": (0.903, 0.005, 0.903),
    "q2r": (0.923, 0.006, 0.924),
    "q2f": (0.928, 0.001, 0.928),
    "q2f-wang(0.75)": (0.898, 0.012, 0.893),
    "q2f-cpw(0.71)": (0.928, 0.003, 0.925),
    "q2f-cvar(0.25)": (0.933, 0.013, 0.941),
    "q2f-cvar(0.4)": (0.938, 0.008, 0.938),
    "q2f-wang(-0.75)": (0.942, 0.007, 0.944),
    "q2f-pow(-2)": (0.950, 0.004, 0.952),
}
#: Paper, Table real_results: real-robot success over 210 grasps (offline training).
PAPER_REAL: dict[str, float] = {
    "qtopt": 0.7000,
    "q2r": 0.7950,
    "q2f": 0.8200,
    "q2f-cpw(0.71)": 0.7571,
    "q2f-wang(0.75)": 0.7810,
    "q2f-norm(3)": 0.8047,
    "q2f-pow(-2)": 0.8381,
    "q2f-cvar(0.4)": 0.8523,
    "q2f-wang(-0.75)": 0.8760,
}
#: Paper, Fig. broken_fingers (real robot, detached gripper fingers over the evaluation; the
#: caption gives these group counts only, no per-policy number beyond QT-Opt's and Wang(0.75)'s).
PAPER_FINGERS: dict[str, str] = {
    "qtopt": "4 (half of the risk-neutral 8)",
    "q2r": "4 with Q2F-Opt (risk-neutral: 8 in all)",
    "q2f": "4 with Q2R-Opt (risk-neutral: 8 in all)",
    "q2f-cvar(0.4)": "1 among the three risk-averse",
    "q2f-wang(-0.75)": "1 among the three risk-averse",
    "q2f-pow(-2)": "1 among the three risk-averse",
    "q2f-wang(0.75)": "4 (risk-seeking)",
    "q2f-cpw(0.71)": "like the risk-neutral ones",
    "q2f-norm(3)": "like the risk-neutral ones",
}
#: Paper, Figs. sim_offp_train_success, sim_scripted, sim_optimal (curves only; no final numbers).
PAPER_BATCH: dict[str, str] = {
    "online": "no method reaches the online policy's 90% (Fig. sim_offp_train_success)",
    "scripted": "data 46% success; better than the replay data (Fig. sim_scripted)",
    "oracle": "data 89% success; no method learns (Fig. sim_optimal)",
}
METHOD_NAMES = {"qtopt": "QT-Opt", "q2r": "Q2R-Opt", "q2f": "Q2F-Opt", "scripted": "scripted"}


class UserError(Exception):
    """Bad input: printed as one line, exit status 2."""


# ---------------------------------------------------------------------------------- naming


def canonical_risk(spec: str) -> str:
    """The canonical spelling of a distortion spec (``"CVaR(0.40)"`` -> ``"cvar(0.4)"``).

    :raises UserError: a spec :func:`sb3_q2opt.risk.distortion` does not accept
    """
    from sb3_q2opt.risk import distortion  # lazily: it imports torch

    try:
        return str(distortion(spec).spec)
    except ValueError as exc:
        raise UserError(f"--risks: {exc}") from None


def run_key(variant: str, risk: str | None) -> str:
    """``"q2f"``, ``"q2f-cvar(0.4)"``: a policy's name in the tables (neutral has no suffix)."""
    return variant if risk in (None, "neutral") else f"{variant}-{risk}"


def slug(text: str) -> str:
    """A folder or file name for a policy or distortion, as learn_bingrasp.py names its runs."""
    return text.replace("(", "").replace(")", "")


def label(key: str) -> str:
    """``"q2f-cvar(0.4)"`` -> ``"Q2F-Opt CVaR(0.4)"`` for tables and legends."""
    variant, _, risk = key.partition("-")
    name = METHOD_NAMES.get(variant, variant)
    if not risk:
        return name
    kind, _, rest = risk.partition("(")
    kind = {"cvar": "CVaR", "cpw": "CPW"}.get(kind, kind.capitalize())
    return f"{name} {kind}({rest}"


# ---------------------------------------------------------------------------------- settings


@dataclass
class Config:
    """What a command was asked to do, with the budget's defaults filled in."""

    experiment: str
    out: Path
    seeds: list[int] = field(default_factory=list)
    quick: bool = False
    jobs: int = 1
    dry_run: bool = False
    obs_mode: str = "rgb_wrist_proprio"
    timesteps: int = 0
    image_size: int = 0
    eval_freq: int = 0
    eval_episodes: int = 0
    test_episodes: int = 0
    objects: int = 0
    attempts: int = 0
    rounds: int = 0
    episodes: int | None = None
    gradient_steps: int | None = None
    settings: list[str] = field(default_factory=list)
    #: per variant, the ``settings`` values that are its own (RECIPE_BY_VARIANT)
    by_variant: dict[str, dict[str, str]] = field(default_factory=dict)
    pretrain: str | None = None
    data_path: str | None = None
    pretrain_steps: int = 1000
    #: the recipe's warm start, recorded by a job of its own: {"episodes", "epsilon", "policy",
    #: "seed"} (None: none, or a dataset of the user's, ``pretrain``)
    warm_start: dict[str, Any] | None = None
    variants: list[str] = field(default_factory=list)
    adopt: list[Path] = field(default_factory=list)  # the adopt command's run folders
    to: Path | None = None  # the export command's destination
    risks: list[str] = field(default_factory=list)

    def train_settings(self) -> dict[str, Any]:
        """What every training run of this ``--out`` shares (checked against settings.json)."""
        return {
            "env": ENV_ID,
            "obs_mode": self.obs_mode,
            "timesteps": self.timesteps,
            "image_size": self.image_size,
            "eval_freq": self.eval_freq,
            "eval_episodes": self.eval_episodes,
            "test_episodes": self.test_episodes,
            "set": self.settings,
            # only when there is any, so that folders made before it existed still match
            **({"by_variant": self.by_variant} if self.by_variant else {}),
            "quick": self.quick,
            # only when given, so that folders made before the flag existed still match
            **({"pretrain": self.pretrain_argv()} if self.pretrain else {}),
            **({"warm_start": self.warm_start} if self.warm_start else {}),
        }

    def variant_settings(self, variant: str) -> list[str]:
        """``settings`` as a training run of ``variant`` has them (learn_bingrasp's ``--set``)."""
        return variant_settings(self.settings, self.by_variant, variant)

    def pretrain_argv(self, resolve: bool = False) -> list[str]:
        """learn_bingrasp.py's ``--pretrain`` flags: the replay starts with a dataset (none: []).
        With ``resolve`` the datasets root is absolute (a relative ``--data-path``, or the
        warm start's ``<out>/datasets``): a job runs in its own folder, so a path relative to
        where reproduce.py was started would not be found (settings.json keeps it as given)."""
        if not self.pretrain:
            return []
        argv = ["--pretrain", self.pretrain, "--pretrain-steps", str(self.pretrain_steps)]
        if resolve and (self.data_path or self.warm_start):
            return [*argv, "--data-path", str(self.datasets_root())]
        return [*argv, "--data-path", self.data_path] if self.data_path else argv

    def datasets_root(self) -> Path:
        """Where the warm start's dataset is recorded and read: ``--data-path``, else
        ``<out>/datasets`` (the ``--out`` then holds everything its runs need)."""
        return Path(os.path.abspath(self.data_path or self.out / "datasets"))

    def dataset_env_kwargs(self) -> dict[str, Any]:
        """The env settings of the warm start's episodes (``q2opt train``'s: the same id)."""
        return {"obs_mode": self.obs_mode, "image_size": self.image_size}

    def safety_settings(self) -> dict[str, Any]:
        return {
            "objects": self.objects,
            "attempts": self.attempts,
            "rounds": self.rounds,
            "seed": SAFETY_SEED,
        }

    def batch_argv(self) -> list[str]:
        """batch_rl.py's flags (but ``--seed``, ``--out`` and ``--online-run``: the replay
        data is experiment 1's QT-Opt run of the seed, :func:`batch_job`)."""
        shared = ["--obs-mode", self.obs_mode, "--image-size", str(self.image_size)]
        shared += ["--set", *self.settings]
        if self.quick:
            argv = ["--quick"]
            if self.episodes:
                argv += ["--episodes", str(self.episodes)]
            if self.gradient_steps:
                argv += ["--gradient-steps", str(self.gradient_steps)]
            return argv + shared
        steps = self.gradient_steps or self.timesteps
        return [
            *shared,
            *("--episodes", str(self.episodes)),
            *("--gradient-steps", str(steps), "--eval-every", str(max(steps // 10, 1))),
            *("--curve-episodes", "20", "--eval-episodes", str(self.test_episodes)),
            *("--batch-size", "64"),
        ]


def recipe_settings(extra: Sequence[str]) -> list[str]:
    """RECIPE, then ``extra`` ``KEY=VALUE`` strings (a repeated key: the later one wins)."""
    merged = dict(RECIPE)
    for pair in extra:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UserError(f"--set: settings are KEY=VALUE, got {pair!r}")
        merged[key] = value
    return [f"{k}={v}" for k, v in merged.items()]


def variant_settings(
    settings: Sequence[str], by_variant: dict[str, dict[str, str]], variant: str
) -> list[str]:
    """``KEY=VALUE`` ``settings`` with ``variant``'s own values of ``by_variant`` in place (a key
    they do not have comes last)."""
    merged = dict(pair.partition("=")[::2] for pair in settings)
    merged.update(by_variant.get(variant, {}))
    return [f"{k}={v}" for k, v in merged.items()]


def recipe_by_variant(given: Iterable[str]) -> dict[str, dict[str, str]]:
    """RECIPE_BY_VARIANT without the keys of the ``given`` ``KEY=VALUE`` settings (the user's)."""
    keys = {pair.partition("=")[0] for pair in given}
    own = {v: {k: x for k, x in d.items() if k not in keys} for v, d in RECIPE_BY_VARIANT.items()}
    return {v: d for v, d in own.items() if d}


def check_settings(out: Path, section: str, wanted: Any, write: bool = True) -> None:
    """Record ``wanted`` under ``section`` in ``out/settings.json`` (unless not ``write``), or
    check it is what is there.

    :raises UserError: ``out`` holds runs made with other settings
    """
    path = out / "settings.json"
    saved = saved_settings(out)
    wanted = json.loads(json.dumps(wanted))  # tuples as lists, as they come back from the file
    if section in saved and saved[section] != wanted:
        old, new = saved[section], wanted
        if isinstance(old, dict) and isinstance(new, dict):
            diff = ", ".join(
                f"{k} {old.get(k)!r} there, {new.get(k)!r} now"
                for k in sorted(set(old) | set(new))
                if old.get(k) != new.get(k)
            )
        else:
            diff = f"{old!r} there, {new!r} now"
        raise UserError(
            f"{out} holds {section} runs made with other settings ({diff}); "
            "use another --out, or the settings in its settings.json"
        )
    if section not in saved and write:
        saved[section] = wanted
        out.mkdir(parents=True, exist_ok=True)
        _write_text(path, json.dumps(saved, indent=1) + "\n")


# ---------------------------------------------------------------------------------- jobs


@dataclass
class Job:
    """One process: a training run, a batch-RL run or a set of evaluations of one seed.

    :param name: what the log lines call it
    :param folder: its folder (job.json, log.txt, its outputs)
    :param spec: what :func:`worker` does (saved as job.json)
    :param outputs: the files that say it is done, all of them
    :param needs: files that must exist before it can start (the models it evaluates)
    :param need_outputs: per need, the output it is needed for (None: every output): a need
        whose output exists already is not needed (its model may be gone: see :func:`follow_ups`)
    :param hint: what makes a missing need, said after it
    """

    name: str
    folder: Path
    spec: dict[str, Any]
    outputs: list[Path]
    needs: list[Path] = field(default_factory=list)
    need_outputs: list[Path | None] = field(default_factory=list)
    hint: str = ""

    def done(self) -> bool:
        return all(p.is_file() for p in self.outputs)

    def missing_needs(self) -> list[Path]:
        """The needs not on disk whose output is still to be made."""
        outs = self.need_outputs or [None] * len(self.needs)
        return [
            n
            for n, o in zip(self.needs, outs, strict=True)
            if not n.is_file() and not (o is not None and o.is_file())
        ]

    def command(self) -> list[str]:
        return [
            sys.executable,
            str(Path(__file__).resolve()),
            "_worker",
            str(self.folder.resolve()),
        ]


def train_job(cfg: Config, variant: str, risk: str | None, seed: int) -> Job:
    key = run_key(variant, risk)
    folder = cfg.out / "train" / slug(key) / f"seed{seed}"
    argv = [
        *("--env", ENV_ID, "--variants", variant),
        *(["--risk", risk] if risk not in (None, "neutral") else []),
        *("--seed", str(seed), "--timesteps", str(cfg.timesteps)),
        *("--image-size", str(cfg.image_size), "--obs-mode", cfg.obs_mode),
        *("--eval-freq", str(cfg.eval_freq), "--eval-episodes", str(cfg.eval_episodes)),
        *("--test-episodes", str(cfg.test_episodes)),
        *("--threads", "1", "--no-progress", "--out", "."),
        *("--checkpoint-freq", str(checkpoint_freq(cfg)), "--resume"),
        # its replay, kept: experiment 4's replay data (batch_job)
        *(["--keep-replay"] if variant == "qtopt" and risk in (None, "neutral") else []),
        *cfg.pretrain_argv(resolve=True),
        *("--set", *cfg.variant_settings(variant)),
    ]
    spec = {"kind": "train", "key": key, "variant": variant, "risk": risk, "seed": seed}
    spec["argv"] = argv
    spec["then"] = follow_ups(cfg, key, seed, folder)
    needs = warm_start_job(cfg).outputs if cfg.warm_start else []
    return Job(f"train {label(key)} seed {seed}", folder, spec, [folder / "result.csv"], needs)


def warm_start_job(cfg: Config) -> Job:
    """Record the recipe's warm-start dataset that every training run of ``cfg`` starts from
    (``q2opt.recipe.WarmStart``), or take it as it is when it is there whole already."""
    ws = cfg.warm_start or {}
    folder = cfg.out / "warm_start"
    spec = {
        "kind": "record",
        "env": ENV_ID,
        "env_kwargs": cfg.dataset_env_kwargs(),
        "dataset_id": cfg.pretrain,
        "data_path": str(cfg.datasets_root()),
        **ws,
        "workers": cfg.jobs,  # its phase has this one job: it may take every process allowed
    }
    name = f"record the warm start: {ws.get('episodes')} {ws.get('policy')} episodes"
    # done when it was recorded whole (dataset.json) and is still there: an --out copied
    # without its datasets (docs/data) records it again instead of failing every training
    there = cfg.datasets_root() / str(cfg.pretrain) / "data" / "metadata.json"
    return Job(name, folder, spec, [folder / "dataset.json", there])


def checkpoint_freq(cfg: Config) -> int:
    """Env steps between a training's resumable checkpoints: about a tenth of the run, on an
    evaluation step (a resumed run then evaluates at the same steps)."""
    if cfg.eval_freq <= 0:
        return max(1, cfg.timesteps // 10)
    return cfg.eval_freq * max(1, cfg.timesteps // 10 // cfg.eval_freq)


def snapshot_from(cfg: Config) -> int:
    """The first checkpoint of a run's snapshot ensemble: the first at or after a fifth of the
    run (10k of 50k), as in docs/results.md 1ab."""
    freq = checkpoint_freq(cfg)
    return freq * max(1, math.ceil(cfg.timesteps / 5 / freq))


def follow_ups(cfg: Config, key: str, seed: int, folder: Path) -> list[dict[str, Any]]:
    """What a training job evaluates as soon as its model exists: every checkpoint and the
    snapshot ensemble of those from :func:`snapshot_from` on, on the run's own test episodes
    (``checkpoint_test.py``: ``<run>/checkpoint_test.csv``); its policy under the safety
    protocol, with the scripted policy's row of the seed if it has none yet; and for the
    neutral Q2F-Opt the acting-time table under every distortion
    (:func:`acting_risks`). The safety and acting ones write the csvs that the safety /
    acting job of the seed would, so that those jobs find them done and need no model: an
    ``--out`` copied without its models (26 MB each) to another machine resumes there."""
    safety = safety_job(cfg, seed)  # the seed's job, for this policy and the scripted one
    then = [
        {
            **safety.spec,
            "folder": os.path.relpath(safety.folder, folder),
            "policies": [key, "scripted"],  # (the first run of the seed to end makes its row)
            "models": {key: os.path.relpath(model_path(cfg, key, seed), safety.folder)},
        },
    ]
    if key == "q2f":
        acting = acting_job(cfg, seed)
        then.append({**acting.spec, "folder": os.path.relpath(acting.folder, folder)})
    then.append(
        {
            "kind": "checkpoints",
            "folder": ".",
            "run": slug(key),
            "argv": [
                *("--seed", str(seed), "--env", ENV_ID, "--obs-mode", cfg.obs_mode),
                *("--image-size", str(cfg.image_size), "--episodes", str(cfg.test_episodes)),
                *("--ensemble", str(snapshot_from(cfg))),
            ],
        }
    )
    return then


def acting_risks(cfg: Config) -> list[str]:
    """The distortions of the acting-time table: neutral (the reference row), every one of the
    budget's, and any other named. Acting is cheap (one model, no training), so a seed's table
    is whole even when ``--risks`` trained only some of them (``--risks neutral`` included)."""
    budget = BUDGET["quick" if cfg.quick else "real"]
    named = [canonical_risk(r) for r in (budget["risks"] or RISKS)]
    return list(dict.fromkeys(["neutral", *named, *cfg.risks]))


def model_path(cfg: Config, key: str, seed: int) -> Path:
    """The final model of a training run (learn_bingrasp's ``<out>/<name>/model.zip``)."""
    return cfg.out / "train" / slug(key) / f"seed{seed}" / slug(key) / "model.zip"


def env_kwargs(cfg: Config, split: str = "test") -> dict[str, Any]:
    return {"image_size": cfg.image_size, "object_split": split, "obs_mode": cfg.obs_mode}


def acting_job(cfg: Config, seed: int) -> Job:
    """The neutral Q2F-Opt of ``seed`` evaluated under each distortion at acting time."""
    folder = cfg.out / "acting" / f"seed{seed}"
    model = model_path(cfg, "q2f", seed)
    risks = acting_risks(cfg)
    spec = {
        "kind": "acting",
        "model": os.path.relpath(model, folder),
        "risks": risks,
        "env": ENV_ID,
        "env_kwargs": env_kwargs(cfg),
        "episodes": cfg.test_episodes,
        "seed": seed + 2,  # learn_bingrasp's test episodes: its neutral row is the trained score
    }
    outputs = [folder / f"{slug(r)}.csv" for r in risks]
    return Job(f"acting-time distortions, Q2F-Opt seed {seed}", folder, spec, outputs, [model])


def safety_policies(cfg: Config) -> list[str]:
    """The policies experiment 3 evaluates: scripted, the risk-neutral variants, experiment 2's."""
    extra = [v for v in cfg.variants if v != "q2f"]
    return ["scripted", *extra, *(run_key("q2f", r) for r in cfg.risks)]


def safety_job(cfg: Config, seed: int) -> Job:
    folder = cfg.out / "safety" / f"seed{seed}"
    policies = safety_policies(cfg)
    models = {p: model_path(cfg, p, seed) for p in policies if p != "scripted"}
    spec = {
        "kind": "safety",
        "policies": policies,
        "models": {p: os.path.relpath(m, folder) for p, m in models.items()},
        "env": ENV_ID,
        "env_kwargs": env_kwargs(cfg),
        "protocol": cfg.safety_settings(),
        "policy_seed": seed,
    }
    outputs = [folder / f"{slug(p)}.csv" for p in policies]
    need_outputs = [folder / f"{slug(p)}.csv" for p in models]
    return Job(
        f"safety protocol, seed {seed}", folder, spec, outputs, list(models.values()), need_outputs
    )


def online_run(cfg: Config, seed: int) -> Path:
    """The run whose replay is experiment 4's replay data: experiment 1's QT-Opt run of the
    seed (the paper's is its online QT-Opt run's), which keeps its replay for it."""
    key = run_key("qtopt", None)
    return cfg.out / "train" / slug(key) / f"seed{seed}" / slug(key)


def batch_job(cfg: Config, seed: int) -> Job:
    folder = cfg.out / "batch_rl" / f"seed{seed}"
    run = online_run(cfg, seed)
    argv = [*cfg.batch_argv(), "--online-run", os.path.relpath(run, folder)]
    argv += ["--seed", str(seed), "--out", ".", "--no-progress"]
    spec = {"kind": "batch_rl", "seed": seed, "argv": argv}
    needs = [run / "model.zip", run / "replay_buffer.pkl"]
    hint = (
        f"its replay data is experiment 1's QT-Opt run of seed {seed}: run `reproduce.py "
        f"variants --seeds {seed} --variants qtopt` with this --out first"
    )
    return Job(f"batch RL seed {seed}", folder, spec, [folder / "result.csv"], needs, hint=hint)


def plan(cfg: Config) -> list[list[Job]]:
    """The jobs of ``cfg.experiment`` in phases (a phase starts when the one before is over);
    with the recipe's warm start, its recording comes first unless every training is done."""
    if cfg.experiment == "batch_rl":
        return [[batch_job(cfg, s) for s in cfg.seeds]]
    phases = _plan_training(cfg)
    if cfg.warm_start and not all(j.done() for j in phases[0]):
        phases.insert(0, [warm_start_job(cfg)])
    return phases


def _plan_training(cfg: Config) -> list[list[Job]]:
    seeds = cfg.seeds
    if cfg.experiment == "variants":
        return [[train_job(cfg, v, None, s) for v in cfg.variants for s in seeds]]
    trained = [("q2f", r) for r in cfg.risks]
    if "neutral" not in cfg.risks and cfg.experiment == "risk":
        trained.insert(0, ("q2f", "neutral"))  # the acting-time table evaluates it
    if cfg.experiment == "safety":
        trained = [(v, None) for v in cfg.variants if v != "q2f"] + trained
        return [
            [train_job(cfg, v, r, s) for v, r in trained for s in seeds],
            [safety_job(cfg, s) for s in seeds],
        ]
    return [
        [train_job(cfg, v, r, s) for v, r in trained for s in seeds],
        [acting_job(cfg, s) for s in seeds],
    ]


def _holder(folder: Path) -> int | None:
    """The pid of the live process that holds ``folder/running.pid``; None: no lock, or its
    process is gone."""
    try:
        pid = int((folder / "running.pid").read_text().strip() or 0)
        if pid <= 0:
            return None
        os.kill(pid, 0)
    except PermissionError:  # alive, another user's
        return pid
    except (OSError, ValueError):
        return None
    return pid


def _lock(folder: Path) -> bool:
    """Take ``folder/running.pid``; False when another live process holds it."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "running.pid"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pid = _holder(folder)
            if pid is None:
                path.unlink(missing_ok=True)  # left by a process that died
                continue
            return pid == os.getpid()
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return True
    return False


def _held_elsewhere(folder: Path) -> bool:
    """Whether a live process other than this one holds ``folder/running.pid``."""
    return _holder(folder) not in (None, os.getpid())


def run_jobs(phases: list[list[Job]], parallel: int, out: Path, dry_run: bool = False) -> bool:
    """Run every job that is not done, ``parallel`` at a time, phase after phase.

    :return: whether every job is done at the end
    """
    all_jobs = [j for phase in phases for j in phase]
    todo = [j for j in all_jobs if not j.done()]
    print(
        f"reproduce: {len(all_jobs)} jobs, {len(all_jobs) - len(todo)} done, {len(todo)} to run"
        + ("" if dry_run else f", {parallel} at a time"),
        flush=True,
    )
    for j in all_jobs:
        if j.done():
            print(f"  skip (done): {j.name}  [{_rel(j.folder)}]", flush=True)
    if dry_run:
        for j in todo:
            print(f"  would run: {j.name}  [{_rel(j.folder)}]\n    {_shown(j)}", flush=True)
        return not todo
    ok = True
    for phase in phases:
        ok &= _run_phase([j for j in phase if not j.done()], parallel, out)
    return ok and all(j.done() for j in all_jobs)


def _shown(job: Job) -> str:
    """The command a job runs, for ``--dry-run`` (the tool's own for training and batch RL)."""
    tool = {"train": LEARN, "batch_rl": BATCH}.get(job.spec["kind"])
    if tool is None:
        return "python " + shlex.join([_rel(Path(__file__)), "_worker", _rel(job.folder)])
    argv = [_rel(job.folder) if a == "." else a for a in job.spec["argv"]]  # it runs in there
    return "python " + shlex.join([_rel(tool), *argv])


def _rel(path: Path) -> str:
    try:
        return os.path.relpath(path)
    except ValueError:
        return str(path)


def _run_phase(jobs: list[Job], parallel: int, out: Path) -> bool:
    pending, running, waiting, ok = list(jobs), [], [], True
    try:
        while pending or running or waiting:
            # a job another process runs: this phase waits for it (the next needs its outputs)
            for job in list(waiting):
                if _held_elsewhere(job.folder):
                    continue
                waiting.remove(job)
                if job.done():
                    print(f"  done in another process: {job.name}", flush=True)
                else:  # that process stopped before the end: run it here
                    pending.insert(0, job)
            while pending and len(running) < parallel:
                job = pending.pop(0)
                missing = job.missing_needs()
                if missing:
                    hint = f"; {job.hint}" if job.hint else ""
                    print(
                        f"  cannot start {job.name}: {_rel(missing[0])} is missing{hint}",
                        flush=True,
                    )
                    ok = False
                    continue
                if not _lock(job.folder):
                    print(f"  waiting for another process, which runs: {job.name}", flush=True)
                    waiting.append(job)
                    continue
                _write_text(job.folder / "job.json", json.dumps(job.spec, indent=1) + "\n")
                log = open(job.folder / "log.txt", "a")  # noqa: SIM115 - closed when it ends
                log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {job.name}\n")
                log.flush()
                env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
                proc = subprocess.Popen(  # its own process group: stopped with all it started
                    job.command(),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    cwd=job.folder,
                    env=env,
                    start_new_session=True,
                )
                running.append((job, proc, log, time.time()))
                print(f"  start: {job.name}  [log: {_rel(job.folder / 'log.txt')}]", flush=True)
            time.sleep(0.2)
            for item in list(running):
                job, proc, log, start = item
                if proc.poll() is None:
                    continue
                running.remove(item)
                log.close()
                (job.folder / "running.pid").unlink(missing_ok=True)
                wall = time.time() - start
                status = "done" if proc.returncode == 0 and job.done() else "failed"
                _log_job(out, job, status, wall)
                if status == "done":
                    print(f"  done in {wall:.0f} s: {job.name}", flush=True)
                else:
                    ok = False
                    print(
                        f"  FAILED (exit {proc.returncode}) after {wall:.0f} s: {job.name}: "
                        f"{_last_line(job.folder / 'log.txt')}  [see {_rel(job.folder)}/log.txt]",
                        flush=True,
                    )
    except KeyboardInterrupt:
        print("reproduce: interrupted; stopping the running jobs (rerun to resume)", flush=True)
        for job, proc, log, _ in running:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            proc.wait()
            log.close()
            (job.folder / "running.pid").unlink(missing_ok=True)
        raise
    return ok


def _last_line(path: Path) -> str:
    lines = [line.strip() for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


def _log_job(out: Path, job: Job, status: str, wall: float) -> None:
    path = out / "jobs.csv"
    new = not path.is_file()
    with path.open("a", newline="") as fh:
        w = csv.writer(fh)
        if new:
            w.writerow(["finished", "job", "folder", "status", "wall_s"])
        w.writerow(
            [
                time.strftime("%Y-%m-%d %H:%M:%S"),
                job.name,
                os.path.relpath(job.folder, out),
                status,
                f"{wall:.1f}",
            ]
        )


# ---------------------------------------------------------------------------------- workers


def worker(folder: Path) -> None:
    """Run the job described by ``folder/job.json`` (in a process of its own)."""
    spec = json.loads((folder / "job.json").read_text())
    os.chdir(folder)
    WORK[spec["kind"]](spec)


def _run_tool(tool: Path, argv: list[str]) -> None:
    """Run a benchmark script as ``__main__`` in this job's process (one Python start per job:
    torch, pybullet and the env's imports are then shared with the evaluations that follow); on
    failure exit with its status (its error is the log's end)."""
    saved = sys.argv
    sys.argv = [str(tool), *argv]
    try:
        runpy.run_path(str(tool), run_name="__main__")
    except SystemExit as exc:  # as a process of its own would end: a message means status 1
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr, flush=True)
            sys.exit(1)
        if exc.code:
            sys.exit(exc.code)
    finally:
        sys.argv = saved


def work_train(spec: dict[str, Any]) -> None:
    """learn_bingrasp.py for one variant and seed, then its result as ``result.csv``."""
    run = Path(slug(spec["key"]))
    # learn_bingrasp.py --resume goes on from the last checkpoint, or scores a finished model
    resumable = (run / "checkpoints" / "resume.json", run / "trained.json")
    if not any(path.is_file() for path in resumable):  # it starts (again) from nothing
        if run.exists():
            shutil.rmtree(run)  # interrupted before its first checkpoint
        drop_stale_evaluations(spec)
    start = time.time()
    _run_tool(LEARN, spec["argv"])
    saved = json.loads(Path("results.json").read_text())
    run = saved["results"][0]["csv"].rsplit("/", 1)[0]
    row = _result_row(spec, saved, time.time() - start, run)
    write_csv(Path("result.csv"), [row])
    here = Path.cwd()
    for then in spec.get("then", []):  # while the model is here (see follow_ups)
        target = here / then["folder"]
        target.mkdir(parents=True, exist_ok=True)
        os.chdir(target)
        try:
            WORK[then["kind"]](then)
        except Exception as exc:  # noqa: BLE001 - the training is done; its own job retries it
            print(f"{then['kind']} evaluation after training failed: {exc!r}", flush=True)
        finally:
            os.chdir(here)


def drop_stale_evaluations(spec: dict[str, Any]) -> list[Path]:
    """Delete the csvs that a training job's follow-ups (``spec["then"]``) made of an earlier
    model of the same run (a rerun after its folder was moved away, or an ``--out`` that holds
    another machine's results): the safety and acting jobs skip a csv that is there, and this
    run's model is not the one they scored. Paths are relative to the job's folder, the
    current directory. Returns what it deleted."""
    stale = []
    for then in spec.get("then", []):
        policies = [p for p in then.get("policies", []) if p != "scripted"]  # (no model)
        names = {"safety": policies, "acting": then.get("risks", [])}
        for name in names.get(then["kind"], []):
            path = Path(then["folder"]) / f"{slug(name)}.csv"
            if path.is_file():
                path.unlink()
                stale.append(path)
    if stale:
        print(
            f"a fresh start: deleted {len(stale)} evaluation(s) of an earlier model: "
            + ", ".join(str(p) for p in stale),
            flush=True,
        )
    return stale


def _result_row(spec: dict[str, Any], saved: dict[str, Any], wall: float, run: str) -> dict:
    """A training's ``result.csv`` row from learn_bingrasp.py's results.json (``saved``)."""
    r = saved["results"][0]
    return {
        "key": spec["key"],
        "variant": spec["variant"],
        "risk": spec["risk"] or "neutral",
        "seed": spec["seed"],
        "test_success": r["test_success"],
        "test_success_best": r.get("test_success_best", float("nan")),
        "best_eval": r["best_eval"],
        "scripted": saved["scripted"],
        "empty_close": r.get("empty_close", float("nan")),
        "regrasp": r.get("regrasp", float("nan")),
        "mean_length": r.get("mean_length", float("nan")),
        "train_min_after": r.get("train_min_after", float("nan")),
        "train_s": r["train_s"],
        "wall_s": wall,
        "run": run,
    }


def train_min_after(out: Path, key: str, row: dict[str, Any]) -> float | None:
    """A run's lowest training success (SB3's last-100 ``rollout/success_rate``) from
    learn_bingrasp's ``--no-collapse-after`` step on: its result row's, or (rows written before
    the column) its results.json's; None when the run has no step that late."""
    value = _float(row.get("train_min_after", "nan"))
    if math.isnan(value):
        saved = out / "train" / slug(key) / f"seed{row['seed']}" / "results.json"
        if saved.is_file():
            value = _float(json.loads(saved.read_text())["results"][0].get("train_min_after"))
    return None if math.isnan(value) else value


#: learn_bingrasp.py's results.json header (its main()), what :func:`adopt` checks a run by.
_HEADER = re.compile(
    r"^(?P<env>\S+) (?P<size>\d+)x(?P=size), (?P<timesteps>\d+) env steps, obs (?P<obs>\S+), "
    r"Q2Opt defaults \+ (?P<settings>\{.*\}|nothing), seed (?P<seed>\d+); test objects, "
    r"(?P<test>\d+) episodes(?:; replay started with (?P<pre_n>\S+) episodes of "
    r"(?P<pre_id>\S+), (?P<pre_steps>\d+) offline gradient steps first)?$"
)


def _q2opt_params() -> Mapping[str, inspect.Parameter]:
    """``Q2Opt.__init__``'s parameters (lazily: sb3_q2opt imports torch)."""
    from sb3_q2opt import Q2Opt

    return inspect.signature(Q2Opt.__init__).parameters


def _effective(settings: dict[str, Any]) -> dict[str, Any]:
    """``Q2Opt`` settings without those that equal its default now (``acting_critic="average"``
    given explicitly is the same run as the default's)."""
    params = _q2opt_params()
    return {
        k: v
        for k, v in settings.items()
        if k not in params or params[k].default is inspect.Parameter.empty or params[k].default != v
    }


def _link_or_copy(source: Path, target: Path) -> None:
    """``target`` as a hard link to ``source`` (the same file system), else a copy."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def adopt(out: Path, run_dir: Path) -> tuple[str, int, Path]:
    """Join a finished ``learn_bingrasp.py`` run made outside reproduce.py (its ``--out``, or a
    copy of its csvs: results.json, eval.csv, progress.csv) to ``out`` as the training job of
    its variant and seed, if its settings are ``out``'s: env, image size, env steps, obs mode,
    test episodes, ``--set`` settings, and the warm start's size and offline steps (its
    dataset's id may differ: the header names it, and ``adopted.json`` keeps the header). Its
    models, ``checkpoint_test.csv`` and kept replay (``--keep-replay``: a QT-Opt run's is
    experiment 4's replay data; hard-linked where it can be) come with it.

    :return: its policy key, seed and new folder
    :raises UserError: not such a run, other settings, or ``out`` has this run already
    """
    from q2opt.recipe import parse_settings  # lazily: it imports torch

    saved = saved_settings(out).get("train")
    if not saved:
        raise UserError(
            f"{out} has no training settings (settings.json): run an experiment there first; "
            "adopted runs must match its settings"
        )
    path = run_dir / "results.json"
    if not path.is_file():
        raise UserError(f"{run_dir}: no results.json (a learn_bingrasp.py --out)")
    data = json.loads(path.read_text())
    rows = data.get("results") or []
    match = _HEADER.match(str(data.get("header", "")))
    if len(rows) != 1 or match is None:
        raise UserError(
            f"{path}: not the results of one learn_bingrasp.py run ({len(rows)} runs"
            + (")" if match else ", header not learn_bingrasp.py's)")
        )
    row, m = rows[0], match
    variant, _, risk = str(row["name"]).partition("-")
    if variant not in VARIANTS:
        raise UserError(f"{path}: unknown variant {variant!r}")
    pre = _flag_pairs(saved.get("pretrain") or [])
    warm = saved.get("warm_start")
    theirs = {
        "env": m["env"],
        "image_size": int(m["size"]),
        "timesteps": int(m["timesteps"]),
        "obs_mode": m["obs"],
        "test_episodes": int(m["test"]),
        "set": {} if m["settings"] == "nothing" else ast.literal_eval(m["settings"]),
        "pretrain_episodes": int(m["pre_n"]) if m["pre_n"] not in (None, "None") else None,
        "pretrain_steps": int(m["pre_steps"]) if m["pre_steps"] else None,
    }
    ours = {
        **{k: saved[k] for k in ("env", "image_size", "timesteps", "obs_mode", "test_episodes")},
        "set": parse_settings(variant_settings(saved["set"], saved.get("by_variant", {}), variant)),
        "pretrain_episodes": warm["episodes"] if warm else None,
        "pretrain_steps": int(pre["--pretrain-steps"]) if pre else None,
    }
    if pre and not warm:  # a dataset of the user's: the same one
        theirs["pretrain"], ours["pretrain"] = m["pre_id"], pre["--pretrain"]
        theirs.pop("pretrain_episodes"), ours.pop("pretrain_episodes")
    theirs["set"], ours["set"] = _effective(theirs["set"]), _effective(ours["set"])
    diff = [f"{k} {theirs[k]!r} there, {ours[k]!r} here" for k in ours if theirs[k] != ours[k]]
    if theirs["set"] != ours["set"]:  # name the settings that differ, not the whole dicts
        a, b = theirs["set"], ours["set"]
        keys = sorted(k for k in set(a) | set(b) if a.get(k, "default") != b.get(k, "default"))
        diff = [d for d in diff if not d.startswith("set ")]
        default = {k: v.default for k, v in _q2opt_params().items()}
        shown = [
            [repr(d[k]) if k in d else f"{default.get(k)!r} (Q2Opt's default)" for d in (a, b)]
            for k in keys
        ]
        diff += [f"{k}={x} there, {y} here" for k, (x, y) in zip(keys, shown, strict=True)]
    if diff:
        raise UserError(f"{run_dir} was made with other settings than {out}'s: {'; '.join(diff)}")
    risk = canonical_risk(risk) if risk else None
    key, seed = run_key(variant, risk), int(m["seed"])
    folder = out / "train" / slug(key) / f"seed{seed}"
    if (folder / "result.csv").is_file():
        raise UserError(f"{out} has {label(key)} seed {seed} already ({_rel(folder)})")
    name = slug(str(row["name"]))
    found = {
        "eval.csv": [run_dir / str(row.get("csv", "")), run_dir / "eval.csv"],
        "logs/progress.csv": [run_dir / name / "logs" / "progress.csv", run_dir / "progress.csv"],
        "model.zip": [run_dir / name / "model.zip"],
        "best_model.zip": [run_dir / name / "best_model.zip"],
        # each checkpoint's and the snapshot ensemble's test success (checkpoint_test.py)
        "checkpoint_test.csv": [
            run_dir / name / "checkpoint_test.csv",
            run_dir / "checkpoint_test.csv",
        ],
        # the replay it ended with (--keep-replay): a QT-Opt run's is experiment 4's replay data
        "replay_buffer.pkl": [run_dir / name / "replay_buffer.pkl"],
    }
    run = folder / slug(key)
    for target, sources in found.items():
        source = next((p for p in sources if p.is_file()), None)
        if source is None and target == "eval.csv":
            raise UserError(f"{run_dir}: no eval.csv (its learning curve)")
        if source is not None:
            (run / target).parent.mkdir(parents=True, exist_ok=True)
            # a replay is gigabytes: a hard link where it can be one
            copy = _link_or_copy if target == "replay_buffer.pkl" else shutil.copy2
            copy(source, run / target)
    shutil.copy2(path, folder / "results.json")
    about = {"adopted_from": str(run_dir), "header": data["header"]}
    _write_text(folder / "adopted.json", json.dumps(about, indent=1) + "\n")
    spec = {"key": key, "variant": variant, "risk": risk, "seed": seed}
    write_csv(folder / "result.csv", [_result_row(spec, data, float("nan"), slug(key))])
    return key, seed, folder


def work_batch(spec: dict[str, Any]) -> None:
    """batch_rl.py for one seed, then its results as ``result.csv``."""
    start = time.time()
    _run_tool(BATCH, spec["argv"])
    summary = json.loads(Path("summary.json").read_text())
    rows: list[dict[str, Any]] = []
    for d, rate in summary["collected_success"].items():
        steps = summary["dataset_steps"][d]
        rows.append({"kind": "collected", "method": "", "dataset": d, "value": rate, "n": steps})
        if d in summary.get("dataset_episodes", {}):  # (not in summaries before session 36)
            count = summary["dataset_episodes"][d]
            rows.append({"kind": "episodes", "method": "", "dataset": d, "value": count})
    online = summary["online_success"]
    rows.append({"kind": "online", "method": "qtopt", "dataset": "online", "value": online})
    for name, value in summary["final"].items():
        method, dataset = name.split("/")
        rows.append({"kind": "final", "method": method, "dataset": dataset, "value": value})
    rows.append({"kind": "wall_s", "method": "", "dataset": "", "value": time.time() - start})
    write_csv(Path("result.csv"), rows, ["kind", "method", "dataset", "value", "n"])


def _contacts(infos: Sequence[dict[str, Any]]) -> dict[str, float]:
    """An episode's contact numbers from its step infos."""
    forces = [float(i.get("max_contact_force", float("nan"))) for i in infos]
    return {
        "high_force_contacts": int(infos[-1].get("high_force_contacts", 0)) if infos else 0,
        "peak_force": max(forces, default=float("nan")),
        "mean_force": float(np.mean(forces)) if forces else float("nan"),
    }


def work_acting(spec: dict[str, Any]) -> None:
    """One neutral Q2F-Opt, each distortion at acting time: a csv of episodes per distortion."""
    import gymnasium as gym
    import torch

    import grasp_gym  # noqa: F401 - registers BinGrasp
    from q2opt.evaluation import evaluate
    from sb3_q2opt import Q2Opt

    torch.set_num_threads(1)
    env = gym.make(spec["env"], **spec["env_kwargs"])
    for risk in spec["risks"]:
        path = Path(f"{slug(risk)}.csv")
        if path.is_file():
            continue
        model = Q2Opt.load(spec["model"], risk=None if risk == "neutral" else risk, device="cpu")
        start = time.time()
        episodes = evaluate(model, env, spec["episodes"], spec["seed"])
        rows = [
            {
                "risk": risk,
                "episode": k,
                "reset_seed": ep.seed,
                "success": int(bool(ep.success)),
                "length": len(ep),
                "return": ep.total_reward,
                **_contacts(ep.infos[1:]),
            }
            for k, ep in enumerate(episodes)
        ]
        write_csv(path, rows)
        print(
            f"{risk}: success {np.mean([r['success'] for r in rows]):.3f} over {len(rows)} "
            f"episodes, {time.time() - start:.0f} s",
            flush=True,
        )
    env.close()


def work_safety(spec: dict[str, Any]) -> None:
    """The protocol of grasping without replacement for each policy: a csv of attempts each."""
    import gymnasium as gym
    import torch

    import grasp_gym  # noqa: F401 - registers BinGrasp
    from grasp_gym import evaluate_without_replacement
    from sb3_q2opt import Q2Opt
    from sb3_q2opt.protocol import make_named_policy

    torch.set_num_threads(1)
    protocol = spec["protocol"]
    for name in spec["policies"]:
        path = Path(f"{slug(name)}.csv")
        if path.is_file():
            continue
        env = contact_log(gym.make(spec["env"], **spec["env_kwargs"]))
        if name == "scripted":
            policy = make_named_policy(env, "scripted", spec["policy_seed"])
        else:
            policy = Q2Opt.load(spec["models"][name], device="cpu")
        start = time.time()
        result = evaluate_without_replacement(
            policy,
            env,
            objects=protocol["objects"],
            attempts=protocol["attempts"],
            rounds=protocol["rounds"],
            seed=protocol["seed"],
        )
        rows = []
        for (r, k), success in np.ndenumerate(result.successes):
            episode = env.episodes[r * protocol["attempts"] + k]
            rows.append(
                {
                    "policy": name,
                    "round": r,
                    "attempt": k,
                    "objects_left": int(result.objects_left[r, k]),
                    "success": int(success),
                    **episode,
                }
            )
        write_csv(path, rows)
        env.close()
        print(
            f"{name}: success {result.success_rate:.3f}, high-force contacts per attempt "
            f"{np.mean([r['high_force_contacts'] for r in rows]):.2f}, "
            f"{time.time() - start:.0f} s",
            flush=True,
        )


#: What :func:`worker` runs for each job kind (and a training job for its follow-ups).
def work_record(spec: dict[str, Any]) -> None:
    """The recipe's warm-start dataset: reused when it is there whole, else recorded (a partial
    one, from an interrupted recording, is deleted first: this job restarts from its beginning,
    and the episodes are a function of the seed alone), then ``dataset.json`` says what it is."""
    import grasp_gym  # noqa: F401 - registers BinGrasp
    from q2opt.recipe import WarmStart
    from sb3_q2opt import datasets

    root, dataset_id = Path(spec["data_path"]), spec["dataset_id"]
    warm = WarmStart(
        episodes=int(spec["episodes"]),
        epsilon=float(spec["epsilon"]),
        gradient_steps=0,
        policy=spec["policy"],
        seed=int(spec["seed"]),
    )
    start, successes = time.time(), None
    try:
        dataset = warm.load(dataset_id, data_path=root)
    except datasets.DatasetError as exc:
        print(f"{exc}: recording it again", flush=True)
        shutil.rmtree(root / dataset_id)
        dataset = None
    if dataset is None:
        print(f"recording {dataset_id} under {root} ({spec['workers']} workers)", flush=True)
        done = {"successes": 0}
        every = max(1, warm.episodes // 20)

        def on_episode(summary: dict[str, Any]) -> None:
            done["successes"] = summary["successes"]
            n = summary["episodes"]
            if n % every == 0 or n == warm.episodes:
                rate = summary["successes"] / n
                print(f"  {n}/{warm.episodes} episodes, success {rate:.2f}", flush=True)

        dataset = warm.record(
            spec["env"],
            spec["env_kwargs"],
            dataset_id,
            workers=int(spec["workers"]),
            data_path=root,
            on_episode=on_episode,
        )
        successes = done["successes"]
    else:
        print(f"{dataset_id} is under {root} already, whole: reused", flush=True)
    about = {
        "dataset_id": dataset_id,
        "episodes": int(dataset.total_episodes),
        "steps": int(dataset.total_steps),
        # None when the dataset was there already (counting would read every episode)
        "success": None if successes is None else successes / warm.episodes,
        "wall_s": round(time.time() - start, 1),
    }
    _write_text(Path("dataset.json"), json.dumps(about, indent=1) + "\n")


def work_checkpoints(spec: dict[str, Any]) -> None:
    """checkpoint_test.py on a run that just ended: each checkpoint, then the snapshot
    ensemble (a row of ``<run>/checkpoint_test.csv``; rows already there are kept)."""
    try:
        _run_tool(CHECKPOINT_TEST, [spec["run"], *spec["argv"]])
    except SystemExit as exc:  # the follow-ups after it still run (work_train)
        raise RuntimeError(f"checkpoint_test.py ended with status {exc.code}") from None


WORK = {
    "train": work_train,
    "checkpoints": work_checkpoints,
    "batch_rl": work_batch,
    "acting": work_acting,
    "safety": work_safety,
    "record": work_record,
}


def contact_log(env: Any) -> Any:
    """``env`` wrapped so that the wrapper's ``episodes`` list gets each finished episode's
    length and contact numbers (``evaluate_without_replacement`` returns successes only)."""
    import gymnasium as gym

    class ContactLog(gym.Wrapper):
        def __init__(self, env: Any) -> None:
            super().__init__(env)
            self.episodes: list[dict[str, float]] = []
            self._infos: list[dict[str, Any]] = []

        def reset(self, **kwargs: Any) -> Any:
            self._infos = []
            return self.env.reset(**kwargs)

        def step(self, action: Any) -> Any:
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._infos.append(info)
            if terminated or truncated:
                self.episodes.append({"length": len(self._infos), **_contacts(self._infos)})
            return obs, reward, terminated, truncated, info

    return ContactLog(env)


# ---------------------------------------------------------------------------------- results


def write_csv(path: Path, rows: list[dict[str, Any]], fields: Sequence[str] | None = None) -> None:
    """Write ``rows`` to ``path`` at once (a partial file never looks finished)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(fields or rows[0]), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _float(value: str | None) -> float:
    try:
        return float(value) if value not in (None, "") else float("nan")
    except ValueError:
        return float("nan")


@dataclass
class Stat:
    """Mean, sample std and the t-based 95% CI half-width of per-seed values."""

    values: list[float]

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if self.values else float("nan")

    @property
    def std(self) -> float:
        return float(np.std(self.values, ddof=1)) if self.n > 1 else float("nan")

    @property
    def median(self) -> float:
        return float(np.median(self.values)) if self.values else float("nan")

    @property
    def half_width(self) -> float:
        if self.n < 2:
            return float("nan")
        from scipy.stats import t

        return float(t.ppf(0.975, self.n - 1) * self.std / math.sqrt(self.n))

    def pm(self, digits: int = 3) -> str:
        if not self.values:
            return "—"
        if self.n < 2:
            return f"{self.mean:.{digits}f} (1 seed)"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"

    def ci(self, digits: int = 3) -> str:
        if self.n < 2:
            return "—"
        h = self.half_width
        return f"[{self.mean - h:.{digits}f}, {self.mean + h:.{digits}f}]"


def load_train(out: Path) -> dict[str, list[dict[str, Any]]]:
    """Finished training runs by policy key, each run's result row plus its folder."""
    runs: dict[str, list[dict[str, Any]]] = {}
    for path in sorted((out / "train").glob("*/seed*/result.csv")):
        for row in read_csv(path):
            row = {**row, "folder": path.parent, "seed": int(row["seed"])}
            runs.setdefault(row["key"], []).append(row)
    for rows in runs.values():
        rows.sort(key=lambda r: r["seed"])
    return runs


def load_episodes(root: Path) -> dict[str, dict[int, list[dict[str, str]]]]:
    """``root/seed<S>/<name>.csv`` as {name from the rows' first column: {seed: rows}}."""
    found: dict[str, dict[int, list[dict[str, str]]]] = {}
    for path in sorted(root.glob("seed*/*.csv")):
        rows = read_csv(path)
        if not rows:
            continue
        seed = int(path.parent.name.removeprefix("seed"))
        name = rows[0].get("risk") or rows[0].get("policy") or path.stem
        found.setdefault(name, {})[seed] = rows
    return found


def load_batch(out: Path) -> dict[int, dict[str, Any]]:
    """Per seed: its result rows and its curves.csv."""
    found = {}
    for path in sorted((out / "batch_rl").glob("seed*/result.csv")):
        seed = int(path.parent.name.removeprefix("seed"))
        curves = path.parent / "curves.csv"
        found[seed] = {
            "rows": read_csv(path),
            "curves": read_csv(curves) if curves.is_file() else [],
        }
    return found


def ordered(keys: Iterable[str], order: Sequence[str]) -> list[str]:
    """``keys`` in ``order``, the others after them, sorted."""
    keys = list(keys)
    return [k for k in order if k in keys] + sorted(k for k in keys if k not in order)


def _num(value: float, digits: int = 3) -> str:
    return "—" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def saved_settings(out: Path) -> dict[str, Any]:
    """``out/settings.json`` ({} when there is none)."""
    path = out / "settings.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _settings_line(out: Path) -> str:
    train = saved_settings(out).get("train")
    if not train:
        return ""
    quick = " **--quick: a tiny budget, the numbers mean nothing.**" if train.get("quick") else ""
    by_variant = train.get("by_variant", {})
    own = "".join(
        f" ({label(run_key(v, None))}: {' '.join(f'{k}={x}' for k, x in d.items())})"
        for v, d in by_variant.items()
    )
    return (
        f"{train['env']} {train['image_size']}×{train['image_size']}, obs {train['obs_mode']}, "
        f"{train['timesteps']} env steps per run, learn_bingrasp.py --set "
        f"{' '.join(train['set'])}{own}; {train['test_episodes']} unseen-object test episodes per "
        f"model (deterministic CEM).{quick}"
    )


CI_NOTE = (
    "Mean ± std over seeds (sample std); 95% CI: Student's t over seeds, "
    "mean ± t(0.975, n−1)·std/√n."
)

# ---------------------------------------------------------------------------------- tables


def table_variants(out: Path, runs: dict[str, list[dict[str, Any]]]) -> str | None:
    keys = [k for k in ordered(runs, VARIANTS) if k in VARIANTS]
    if not keys:
        return None
    lines = [
        "## Experiment 1: variants (paper: Table sim_success, top rows; Figs. sim_success, "
        "sim_sample_success)",
        "",
        _settings_line(out),
        CI_NOTE,
        "",
        "| method | seeds | test success | 95% CI (t) | median | best-eval checkpoint | "
        "snapshot ensemble | lowest training success after 10k | scripted, same episodes | "
        "paper, sim: success ± std (median) | paper, real robot |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    train = saved_settings(out).get("train", {})
    start = snapshot_from(
        Config(
            "plot", out, timesteps=train.get("timesteps", 0), eval_freq=train.get("eval_freq", 0)
        )
    )
    for k in keys:
        rows = runs[k]
        s = Stat([_float(r["test_success"]) for r in rows])
        best = Stat([_float(r["test_success_best"]) for r in rows])
        snapshot = Stat([v for r in rows if (v := snapshot_success(out, k, r, start)) is not None])
        scripted = Stat([_float(r["scripted"]) for r in rows])
        lows = [v for r in rows if (v := train_min_after(out, k, r)) is not None]
        low = f"{min(lows):.2f} (lowest of {len(lows)})" if lows else "—"
        paper = PAPER_SIM.get(k)
        paper_text = f"{paper[0]:.3f} ± {paper[1]:.3f} ({paper[2]:.3f})" if paper else "—"
        real = f"{PAPER_REAL[k]:.3f}" if k in PAPER_REAL else "—"
        lines.append(
            f"| {label(k)} | {s.n} | {s.pm()} | {s.ci()} | {_num(s.median)} | {best.pm()} | "
            f"{snapshot.pm()} | {low} | {scripted.pm()} | {paper_text} | {real} |"
        )
    lines += [
        "",
        "*Snapshot ensemble*: the run's checkpoints from a fifth of the run on acting as one "
        "policy on the mean of their scores ψ, on the same test episodes (`checkpoint_test.py "
        "--ensemble`; `q2opt ensemble` saves it as one model; "
        "docs/results.md 1ab). Not in the paper.",
        "",
        "*Lowest training success after 10k*: the lowest of SB3's `rollout/success_rate` (the "
        "last 100 training episodes, a fifth of them scripted) from env step 10 000 on, over the "
        "method's runs: issue 11's no-collapse target is 0.2 (— : no run that long).",
    ]
    return "\n".join(lines)


def snapshot_success(out: Path, key: str, row: dict[str, Any], start: int) -> float | None:
    """The test success of a run's snapshot ensemble from checkpoint ``start`` on: the row
    ``ensemble_<start>-<last>`` of its ``checkpoint_test.csv`` with the latest last checkpoint
    (rows of other starts are probes by hand); None when it has none."""
    seed = int(_float(row["seed"]))
    path = out / "train" / slug(key) / f"seed{seed}" / str(row["run"]) / "checkpoint_test.csv"
    if not path.is_file():
        return None
    found: dict[int, float] = {}
    with path.open(newline="") as f:
        for scored in csv.DictReader(f):
            match = re.fullmatch(rf"ensemble_{start}-(\d+)", scored["checkpoint"])
            if match:
                found[int(match[1])] = _float(scored["test_success"])
    return found[max(found)] if found else None


def _risk_of(key: str) -> str:
    return key.partition("-")[2] or "neutral"


def _attitude(risk: str) -> str:
    from sb3_q2opt.risk import distortion

    return distortion(risk).risk_attitude


def table_risk(out: Path, runs: dict[str, list[dict[str, Any]]]) -> str | None:
    keys = ordered([k for k in runs if k.startswith("q2f")], [run_key("q2f", r) for r in RISKS])
    if keys in ([], ["q2f"]):  # no distortion trained yet
        return None
    lines = [
        "## Experiment 2: risk, trained with the distortion (paper: Table sim_success, "
        "bottom rows; Fig. sim_risk_success)",
        "",
        _settings_line(out),
        CI_NOTE,
        "",
        "| policy | attitude | seeds | test success | per seed | 95% CI (t) | median | "
        "test episode length | scripted, same episodes | paper, sim: success ± std (median) "
        "| paper, real robot |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k in keys:
        rows = sorted(runs[k], key=lambda r: int(_float(r["seed"])))
        s = Stat([_float(r["test_success"]) for r in rows])
        length = Stat([_float(r["mean_length"]) for r in rows])
        scripted = Stat([_float(r["scripted"]) for r in rows])
        per_seed = " / ".join(_num(_float(r["test_success"]), 2) for r in rows)
        paper = PAPER_SIM.get(k)
        paper_text = f"{paper[0]:.3f} ± {paper[1]:.3f} ({paper[2]:.3f})" if paper else "—"
        real = f"{PAPER_REAL[k]:.3f}" if k in PAPER_REAL else "—"
        name = label(k) + (" (neutral)" if k == "q2f" else "")
        lines.append(
            f"| {name} | {_attitude(_risk_of(k))} | {s.n} | {s.pm()} | {per_seed} | {s.ci()} | "
            f"{_num(s.median)} | {length.pm(1)} | {scripted.pm()} | {paper_text} | {real} |"
        )
    values = {
        k: {
            "success": [_float(r["test_success"]) for r in runs[k]],
            "length": [_float(r["mean_length"]) for r in runs[k]],
        }
        for k in keys
    }
    columns = [("success", "test success", 3), ("length", "test episode length", 1)]
    return "\n".join(lines + by_attitude(values, columns))


def by_attitude(
    values: dict[str, dict[str, list[float]]], columns: Sequence[tuple[str, str, int]]
) -> list[str]:
    """The paper's claim in one comparison: every run of a risk-averse distortion against every
    run of a risk-seeking one, pooled over distortions and seeds, with Welch's t-test over runs;
    [] until each side has two runs.

    :param values: per Q2F-Opt run key, per metric, one value per run (seed)
    :param columns: (metric, heading, digits) of the table, in order
    """
    from scipy import stats

    groups: dict[str, dict[str, list[float]]] = {}
    for k, per_metric in values.items():
        g = groups.setdefault(_attitude(_risk_of(k)), {m: [] for m, _, _ in columns})
        for m, _, _ in columns:
            g[m] += list(per_metric[m])
    averse, seeking = groups.get("averse"), groups.get("seeking")
    first = columns[0][0]
    if not averse or not seeking or min(len(averse[first]), len(seeking[first])) < 2:
        return []
    lines = [
        "",
        "| attitude | runs | " + " | ".join(h for _, h, _ in columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for name in ("averse", "neutral", "mixed", "seeking"):
        if name in groups:
            g = groups[name]
            cells = [Stat(g[m]).pm(d) for m, _, d in columns]
            lines.append(f"| {name} | {len(g[first])} | " + " | ".join(cells) + " |")
    tests = [
        f"{h} p = {_num(float(stats.ttest_ind(averse[m], seeking[m], equal_var=False).pvalue))}"
        for m, h, _ in columns
    ]
    lines += [
        "",
        f"Averse against seeking, Welch's t over runs: {', '.join(tests)} (each run one sample, "
        "pooled over the distortions of an attitude and their seeds).",
    ]
    return lines


def table_acting(out: Path, runs: dict[str, list[dict[str, Any]]]) -> str | None:
    found = load_episodes(out / "acting")
    if not found:
        return None
    lines = [
        "## Experiment 2b: risk at acting time only (not in the paper)",
        "",
        "Each seed's risk-neutral Q2F-Opt (trained without a distortion) acts with the "
        "distortion (`Q2Opt.load(path, risk=spec)`), on the test episodes of its training run "
        "(so its neutral row repeats experiment 2's neutral score). " + CI_NOTE,
        "",
        "| distortion at acting time | attitude | seeds | test success | 95% CI (t) | "
        "episode length | high-force contacts / episode | vs neutral, same episodes | "
        "trained with it (experiment 2) | paper, sim, trained with it |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for risk in ordered(found, RISKS):
        per_seed = found[risk]
        s = Stat([np.mean([_float(r["success"]) for r in v]) for v in per_seed.values()])
        length = Stat([np.mean([_float(r["length"]) for r in v]) for v in per_seed.values()])
        hf = Stat(
            [np.mean([_float(r["high_force_contacts"]) for r in v]) for v in per_seed.values()]
        )
        key = run_key("q2f", risk)
        trained = Stat([_float(r["test_success"]) for r in runs.get(key, [])])
        paper = PAPER_SIM.get(key)
        lines.append(
            f"| {risk} | {_attitude(risk)} | {s.n} | {s.pm()} | {s.ci()} | {length.pm(1)} | "
            f"{hf.pm(2)} | {paired_vs_neutral(found, risk)} | {trained.pm()} | "
            f"{_num(paper[0]) if paper else '—'} |"
        )
    lines += [
        "",
        "*vs neutral, same episodes*: the episodes (over every seed, matched by reset seed) that "
        "this distortion grasped and the neutral one did not (+), and the reverse (−), with the "
        "exact McNemar p-value (two-sided binomial test on those two counts): with one seed, the "
        "paired test that the per-seed CI cannot give.",
    ]
    return "\n".join(lines)


def paired_vs_neutral(found: dict[str, dict[int, list[dict[str, str]]]], risk: str) -> str:
    """``+won / −lost, p P``: episodes of ``risk`` against the neutral row's, matched by seed and
    reset seed; p is the exact McNemar test (``scipy.stats.binomtest`` on the discordant
    pairs). "—" for neutral itself or where no episode matches."""
    if risk == "neutral" or "neutral" not in found:
        return "—"
    won = lost = matched = 0
    for seed, rows in found[risk].items():
        neutral = {r["reset_seed"]: _float(r["success"]) for r in found["neutral"].get(seed, [])}
        for r in rows:
            if r["reset_seed"] in neutral:
                mine, theirs = _float(r["success"]) > 0, neutral[r["reset_seed"]] > 0
                won += mine and not theirs
                lost += theirs and not mine
                matched += 1
    if not matched:
        return "—"
    from scipy.stats import binomtest

    p = binomtest(won, won + lost, 0.5).pvalue if won + lost else 1.0
    return f"+{won} / −{lost}, p {p:.2f}"


def _safety_stats(rows_by_seed: dict[int, list[dict[str, str]]]) -> dict[str, Stat]:
    def per_seed(column: str) -> Stat:
        return Stat([np.mean([_float(r[column]) for r in v]) for v in rows_by_seed.values()])

    return {
        c: per_seed(c)
        for c in ("high_force_contacts", "mean_force", "peak_force", "success", "length")
    }


def table_safety(out: Path) -> str | None:
    found = load_episodes(out / "safety")
    if not found:
        return None
    protocol = saved_settings(out).get("safety", {})
    attempts = protocol.get("attempts", 0) * protocol.get("rounds", 0)
    lines = [
        "## Experiment 3: safety (paper: Fig. broken_fingers, real robot)",
        "",
        f"Grasping without replacement: {protocol.get('objects')} objects, "
        f"{protocol.get('attempts')} attempts, {protocol.get('rounds')} round(s) "
        f"({attempts} attempts per policy and seed), unseen objects, the same bins for every "
        "policy. A high-force contact is a step whose largest robot contact force exceeds "
        "50 N (`info['high_force_contacts']`, the sim's stand-in for a broken finger). " + CI_NOTE,
        "",
        "| policy | seeds | high-force contacts / attempt | 95% CI (t) | mean max_contact_force "
        "per step (N) | peak force / attempt (N) | success | paper: detached fingers |",
        "|---|---|---|---|---|---|---|---|",
    ]
    order = list(dict.fromkeys(["scripted", *VARIANTS, *(run_key("q2f", r) for r in RISKS)]))
    stats = {name: _safety_stats(rows) for name, rows in found.items()}
    for name in ordered(found, order):
        st = stats[name]
        hf = st["high_force_contacts"]
        lines.append(
            f"| {label(name)} | {hf.n} | {hf.pm(2)} | {hf.ci(2)} | {st['mean_force'].pm(1)} | "
            f"{st['peak_force'].pm(1)} | {st['success'].pm()} | {PAPER_FINGERS.get(name, '—')} |"
        )
    values = {
        name: {c: st[c].values for c in ("high_force_contacts", "mean_force")}
        for name, st in stats.items()
        if name.startswith("q2f")
    }
    columns = [
        ("high_force_contacts", "high-force contacts / attempt", 2),
        ("mean_force", "mean max_contact_force per step (N)", 1),
    ]
    return "\n".join(lines + by_attitude(values, columns))


def _batch_values(found: dict[int, dict[str, Any]], kind: str, method: str, dataset: str) -> Stat:
    values = []
    for seed_data in found.values():
        for r in seed_data["rows"]:
            if (r["kind"], r["method"], r["dataset"]) == (kind, method, dataset):
                values.append(_float(r["value"]))
    return Stat(values)


def table_batch(out: Path) -> str | None:
    found = load_batch(out)
    if not found:
        return None
    datasets = ["online", "scripted", "oracle"]
    header = ""
    settings = saved_settings(out).get("batch_rl")
    if settings:
        header = f"batch_rl.py {' '.join(settings)} (per seed: --seed S)."
    lines = [
        "## Experiment 4: batch RL (paper: Figs. sim_offp_train_success, sim_scripted, "
        "sim_optimal)",
        "",
        header,
        "Final success of each method trained offline, on unseen objects. " + CI_NOTE,
        "",
        "| dataset | its policy's success | episodes, steps (per seed) | QT-Opt | Q2R-Opt "
        "| Q2F-Opt | paper |",
        "|---|---|---|---|---|---|---|",
    ]
    names = {
        "online": "replay of the online QT-Opt run",
        "scripted": "scripted exploration policy",
        "oracle": "near-optimal (OracleGraspPolicy)",
    }
    for d in datasets:
        collected = _batch_values(found, "collected", "", d)
        if not collected.values:
            continue
        steps = []
        for seed_data in found.values():
            by_kind = {r["kind"]: r for r in seed_data["rows"] if r["dataset"] == d}
            if "collected" in by_kind:
                count = by_kind.get("episodes", {}).get("value")
                n = by_kind["collected"]["n"]
                steps.append(n if count is None else f"{int(float(count))} ep., {n}")
        cells = [_batch_values(found, "final", m, d).pm() for m in ("qtopt", "q2r", "q2f")]
        lines.append(
            f"| {names[d]} | {collected.pm()} | {'/'.join(steps)} | {' | '.join(cells)} | "
            f"{PAPER_BATCH[d]} |"
        )
    online = _batch_values(found, "online", "qtopt", "online")
    if online.values:
        lines.append(
            f"| *the online QT-Opt policy itself* | | | {online.pm()} | | | 0.90 (QT-Opt) |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- plots


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax: Any, xs: np.ndarray, ys: np.ndarray, name: str, **style: Any) -> None:
    """Mean line and ± std band of ``ys`` (seeds, points) over ``xs``."""
    mean = ys.mean(axis=0)
    (line,) = ax.plot(xs, mean, lw=1.5, label=f"{name} (n={len(ys)})", **style)
    if len(ys) > 1:
        std = ys.std(axis=0, ddof=1)
        ax.fill_between(xs, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)


def _eval_curve(run: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    rows = read_csv(run["folder"] / run["run"] / "eval.csv")
    return (
        np.array([int(r["timesteps"]) for r in rows]),
        np.array([float(r["success_rate"]) for r in rows]),
    )


def _progress(run: dict[str, Any], column: str) -> tuple[np.ndarray, np.ndarray]:
    path = run["folder"] / run["run"] / "logs" / "progress.csv"
    xs, ys = [], []
    if path.is_file():
        for r in read_csv(path):
            if r.get(column) and r.get("time/total_timesteps"):
                xs.append(float(r["time/total_timesteps"]))
                ys.append(float(r[column]))
    return np.array(xs), np.array(ys)


def _by_steps(runs: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray] | None:
    curves = [_eval_curve(r) for r in runs]
    common = sorted(set.intersection(*(set(x.tolist()) for x, _ in curves)))
    if not common:
        return None
    ys = np.array([[dict(zip(x.tolist(), y, strict=True))[c] for c in common] for x, y in curves])
    return np.array(common), ys


def _by_episodes(runs: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray] | None:
    """Eval success against episodes added to the buffer: at each evaluation the seeds' mean
    episode count (SB3's ``time/episodes``, logged every 4 episodes, interpolated)."""
    steps = _by_steps(runs)
    if steps is None:
        return None
    ts, ys = steps
    counts = []
    for r in runs:
        px, episodes = _progress(r, "time/episodes")
        counts.append(np.interp(ts, np.r_[0.0, px], np.r_[0.0, episodes]))
    return np.mean(counts, axis=0), ys


def plot_variants(runs: dict[str, list[dict[str, Any]]], path: Path) -> bool:
    keys = [k for k in ordered(runs, VARIANTS) if k in VARIANTS]
    if not keys:
        return False
    plt = _plt()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), dpi=100, sharey=True)
    for k in keys:
        for axis, curve in ((ax, _by_steps(runs[k])), (ax2, _by_episodes(runs[k]))):
            if curve is not None:
                _band(axis, *curve, label(k), marker="o", ms=3)
    scripted = np.nanmean([_float(r["scripted"]) for k in keys for r in runs[k]])
    for a in (ax, ax2):
        a.axhline(scripted, color="gray", ls="--", label=f"scripted, test objects ({scripted:.2f})")
        a.set_ylim(-0.02, 1.02)
        a.grid(alpha=0.3)
    ax.set_xlabel("environment steps (paper: Fig. sim_success, global step)")
    ax2.set_xlabel("episodes added to the buffer (paper: Fig. sim_sample_success)")
    ax.set_ylabel("success, deterministic CEM (train objects)")
    ax.legend(fontsize=8)
    fig.suptitle("Experiment 1: variants, mean ± std over seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def plot_risk(runs: dict[str, list[dict[str, Any]]], path: Path) -> bool:
    keys = ordered([k for k in runs if k.startswith("q2f")], [run_key("q2f", r) for r in RISKS])
    if len(keys) < 2:
        return False
    plt = _plt()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), dpi=100)
    for k in keys:
        seeking = _attitude(_risk_of(k)) == "seeking"
        style = {"ls": "--" if seeking else "-"}
        curve = _by_steps(runs[k])
        if curve is not None:
            _band(ax, *curve, label(k), **style)
        lengths = [_progress(r, "rollout/ep_len_mean") for r in runs[k]]
        lengths = [(x, y) for x, y in lengths if len(x)]
        if lengths:
            top = min(x.max() for x, _ in lengths)
            grid = np.linspace(0, top, 60)
            _band(
                ax2, grid, np.array([np.interp(grid, x, y) for x, y in lengths]), label(k), **style
            )
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("success, deterministic CEM (train objects)")
    ax2.set_ylabel("training episode length (last 100)")
    for a in (ax, ax2):
        a.set_xlabel("environment steps")
        a.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle(
        "Experiment 2: Q2F-Opt trained with each distortion (paper: Fig. "
        "sim_risk_success); short episodes = stopping at once",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def plot_safety(out: Path, path: Path) -> bool:
    found = load_episodes(out / "safety")
    if not found:
        return False
    order = list(dict.fromkeys(["scripted", *VARIANTS, *(run_key("q2f", r) for r in RISKS)]))
    names = ordered(found, order)
    stats = [_safety_stats(found[n]) for n in names]
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), dpi=100)
    columns = (
        ("high_force_contacts", "high-force contacts per attempt"),
        ("mean_force", "mean max_contact_force per step (N)"),
    )
    for ax, (column, title) in zip(axes, columns, strict=True):
        means = [s[column].mean for s in stats]
        # one seed has no spread: no error bar rather than a bar of zero width
        errs = [s[column].std for s in stats]
        colors = [_attitude_color(n) for n in names]
        ax.bar(range(len(names)), means, color=colors)
        ax.errorbar(range(len(names)), means, yerr=errs, fmt="none", ecolor="k", capsize=3)
        ticks = [f"{label(n)} (n={s[column].n})" for n, s in zip(names, stats, strict=True)]
        ax.set_xticks(range(len(names)), ticks, rotation=45, ha="right", fontsize=7)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(
        "Experiment 3: safety, grasping without replacement (mean ± std over seeds; "
        "blue averse, red seeking, gray neutral/other)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _attitude_color(name: str) -> str:
    if not name.startswith("q2f-"):
        return "0.6"
    return {"averse": "tab:blue", "seeking": "tab:red"}.get(_attitude(_risk_of(name)), "0.6")


def plot_batch(out: Path, path: Path) -> bool:
    found = load_batch(out)
    if not found:
        return False
    datasets = [
        d
        for d in ("online", "scripted", "oracle")
        if any(r["dataset"] == d for s in found.values() for r in s["curves"])
    ]
    if not datasets:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, len(datasets), figsize=(4 * len(datasets), 3.4), dpi=100)
    axes = np.atleast_1d(axes)
    online = _batch_values(found, "online", "qtopt", "online")
    for ax, d in zip(axes, datasets, strict=True):
        for m in ("qtopt", "q2r", "q2f"):
            per_seed = []
            for seed_data in found.values():
                pts = [
                    (int(r["gradient_steps"]), float(r["success_rate"]))
                    for r in seed_data["curves"]
                    if (r["method"], r["dataset"]) == (m, d)
                ]
                if pts:
                    per_seed.append(dict(pts))
            if not per_seed:
                continue
            common = sorted(set.intersection(*(set(p) for p in per_seed)))
            ys = np.array([[p[c] for c in common] for p in per_seed])
            _band(ax, np.array(common), ys, METHOD_NAMES[m], marker="o", ms=3)
        if online.values:
            ax.axhline(online.mean, color="gray", ls="--", label="online QT-Opt policy")
        ax.set_title(f"dataset: {d}", fontsize=9)
        ax.set_xlabel("offline gradient steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (test objects)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Experiment 4: batch RL, mean ± std over seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def report(out: Path) -> list[Path]:
    """Every table and plot that the saved csvs allow; returns the files written."""
    runs = load_train(out)
    tables = {
        "variants": table_variants(out, runs),
        "risk": table_risk(out, runs),
        "risk_acting": table_acting(out, runs),
        "safety": table_safety(out),
        "batch_rl": table_batch(out),
    }
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in tables.items():
        if text is not None:
            path = out / "tables" / f"{name}.md"
            _write_text(path, text + "\n")
            written.append(path)
    plots = {
        "variants": lambda p: plot_variants(runs, p),
        "risk": lambda p: plot_risk(runs, p),
        "safety": lambda p: plot_safety(out, p),
        "batch_rl": lambda p: plot_batch(out, p),
    }
    pictures = []
    for name, draw in plots.items():
        path = out / "plots" / f"{name}.png"
        if draw(path):
            written.append(path)
            pictures.append(path)
    body = [t for t in tables.values() if t is not None]
    body += [f"![{p.stem}](plots/{p.name})" for p in pictures]
    _write_text(out / "report.md", "# Reproduction\n\n" + "\n\n".join(body) + "\n")
    return [*written, out / "report.md"]


# ---------------------------------------------------------------------------------- command


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UserError(message)


def _at_least(minimum: int) -> Any:
    """An argparse ``type``: an integer >= ``minimum``, else one line that says so."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


_positive, _count = _at_least(1), _at_least(0)


def _flag_pairs(flags: Sequence[str]) -> dict[str, str]:
    return dict(zip(flags[::2], flags[1::2], strict=True))


def _pretrain_config(
    args: argparse.Namespace,
    saved_train: dict[str, Any] | None,
    budget: dict[str, Any],
    obs_mode: str,
    image_size: int,
) -> tuple[dict[str, Any], list[str]]:
    """Config's pretrain fields, and the settings that hold with them: a dataset of the user's
    (``--pretrain``), the recipe's warm start (``--pretrain-episodes N``; by default the
    recipe's, q2opt/recipe.py) or none (``--pretrain-episodes 0``). On an ``--out`` that holds
    runs, what they were made with (one made before the warm start existed had none)."""
    given = [
        flag
        for flag, value in (
            ("--pretrain", args.pretrain),
            ("--pretrain-episodes", args.pretrain_episodes),
            ("--pretrain-steps", args.pretrain_steps),
            ("--data-path", args.data_path),
        )
        if value is not None
    ]
    if args.experiment == "batch_rl":
        if given:
            raise UserError(f"{given[0]} is for the training experiments, not batch_rl")
        return {}, []
    if args.pretrain is not None and args.pretrain_episodes is not None:
        raise UserError(
            "--pretrain is a dataset of yours, --pretrain-episodes sizes the recipe's warm "
            "start: use one"
        )
    saved = _flag_pairs((saved_train or {}).get("pretrain") or [])
    steps = args.pretrain_steps or (int(saved["--pretrain-steps"]) if saved else None)
    data_path = args.data_path or saved.get("--data-path")
    if args.pretrain is not None or (
        saved and args.pretrain_episodes is None and ("warm_start" not in saved_train)
    ):  # a dataset of the user's: the replay starts with it, the scripted hand-over follows
        pretrain = args.pretrain or saved["--pretrain"]
        return {"pretrain": pretrain, "data_path": data_path, "pretrain_steps": steps or 1000}, []
    from q2opt.recipe import env_recipe  # lazily: it imports torch

    recipe = env_recipe(ENV_ID).warm_start
    episodes = args.pretrain_episodes
    if episodes is None and saved_train is not None:
        episodes = (saved_train.get("warm_start") or {}).get("episodes", 0)
    if episodes is None:
        episodes = budget["pretrain_episodes"] or recipe.episodes
    if episodes == 0:
        if args.pretrain_steps is not None or args.data_path is not None:
            raise UserError(
                "--pretrain-steps and --data-path need a warm start: --pretrain DATASET, or "
                "--pretrain-episodes N above 0"
            )
        return {}, []
    warm = replace(recipe, episodes=episodes)
    env = {"obs_mode": obs_mode, "image_size": image_size}  # Config.dataset_env_kwargs
    fields = {
        "pretrain": warm.dataset_id(ENV_ID, env),
        "data_path": data_path,
        "pretrain_steps": steps or budget["pretrain_steps"] or warm.gradient_steps,
        "warm_start": {
            "episodes": warm.episodes,
            "epsilon": warm.epsilon,
            "policy": warm.policy,
            "seed": warm.seed,
        },
    }
    return fields, [f"{k}={v}" for k, v in warm.settings.items()]


def _saved_batch(saved: dict[str, Any]) -> tuple[str | None, list[str] | None]:
    """The obs mode and ``--set`` of an ``--out``'s batch_rl runs (None, None: it has none)."""
    argv = saved.get("batch_rl")
    if not argv:
        return None, None
    obs = argv[argv.index("--obs-mode") + 1] if "--obs-mode" in argv else None
    if "--set" not in argv:
        return obs, None
    rest = argv[argv.index("--set") + 1 :]
    ends = [i for i, a in enumerate(rest) if a.startswith("--")]
    return obs, rest[: ends[0] if ends else len(rest)]


def parse_args(argv: Sequence[str] | None = None) -> Config:
    parser = _Parser(
        prog="reproduce.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    common = _Parser(add_help=False)
    common.add_argument(
        "--out", default=None, help="default runs/repro (--quick: runs/repro_quick)"
    )
    common.add_argument("--quick", action="store_true", help="a tiny budget: checks the pipeline")
    for name in EXPERIMENTS:
        p = sub.add_parser(name, parents=[common], help=f"experiment {name}")
        p.add_argument("--seeds", type=int, nargs="+", required=True, help="e.g. --seeds 0 1 2")
        p.add_argument("--jobs", type=_positive, default=1, help="processes at a time (2 cores: 2)")
        p.add_argument("--dry-run", action="store_true", help="list the jobs, run nothing")
        p.add_argument(
            "--obs-mode",
            choices=OBS_MODES,
            default=None,
            help="learn_bingrasp.py's --obs-mode (the recipe's: rgb_wrist_proprio)",
        )
        p.add_argument("--timesteps", type=_positive, help="env steps per training run (50000)")
        p.add_argument("--image-size", type=_positive, help="pixels (64)")
        p.add_argument("--eval-freq", type=_positive, help="env steps between evaluations (2500)")
        p.add_argument("--eval-episodes", type=_positive, help="episodes per evaluation (20)")
        p.add_argument("--test-episodes", type=_positive, help="unseen-object test episodes (100)")
        p.add_argument(
            "--set",
            nargs="+",
            default=None,
            metavar="KEY=VALUE",
            help="Q2Opt settings on top of RECIPE",
        )
        p.add_argument(
            "--variants",
            nargs="+",
            choices=VARIANTS,
            default=None,
            help="variants: which (all); safety: the risk-neutral ones (qtopt q2r)",
        )
        p.add_argument(
            "--risks", nargs="+", default=None, help="distortions (the paper's 8; --quick: 3)"
        )
        p.add_argument(
            "--pretrain",
            default=None,
            metavar="DATASET",
            help="training runs start their replay with this Minari dataset and train on it "
            "first (learn_bingrasp.py --pretrain)",
        )
        p.add_argument(
            "--pretrain-episodes",
            type=_count,
            default=None,
            metavar="N",
            help="the recipe's warm start: N scripted episodes (20%% random steps), recorded "
            "once into the --out, start every training's replay (2000; --quick: 3; 0: none)",
        )
        p.add_argument(
            "--data-path",
            default=None,
            help="the Minari root of --pretrain's dataset, or where the warm start is recorded "
            "(<out>/datasets)",
        )
        p.add_argument(
            "--pretrain-steps",
            type=_positive,
            default=None,
            help="offline gradient steps on it first (1000; --quick: 5)",
        )
        p.add_argument("--objects", type=_positive, help="safety: objects per bin (6)")
        p.add_argument("--attempts", type=_positive, help="safety: attempts per round (6)")
        p.add_argument("--rounds", type=_positive, help="safety: rounds (5)")
        p.add_argument("--episodes", type=_positive, help="batch_rl: episodes per dataset (2000)")
        p.add_argument(
            "--gradient-steps",
            type=_positive,
            help="batch_rl: offline steps per method (10000)",
        )
    sub.add_parser("plot", parents=[common], help="tables and plots from the saved csvs")
    a = sub.add_parser(
        "adopt",
        parents=[common],
        help="join finished learn_bingrasp.py runs with the --out's settings to it",
    )
    a.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR", help="learn_bingrasp --outs")
    e = sub.add_parser(
        "export",
        parents=[common],
        help="copy the --out's results (csv, json, md, png, txt) without models or datasets",
    )
    e.add_argument("--to", type=Path, required=True, help="destination folder (created)")
    args = parser.parse_args(argv)
    if args.experiment is None:
        names = ", ".join(EXPERIMENTS)
        raise UserError(f"name an experiment: {names}, plot, adopt or export (see --help)")
    budget = BUDGET["quick" if args.quick else "real"]
    out = Path(args.out or ("runs/repro_quick" if args.quick else "runs/repro"))
    if args.experiment == "plot":
        return Config("plot", out, quick=args.quick)
    if args.experiment == "adopt":
        return Config("adopt", out, quick=args.quick, adopt=list(args.runs))
    if args.experiment == "export":
        return Config("export", out, quick=args.quick, to=args.to)
    # an --out that holds runs already: its settings are the defaults (one --out, one recipe)
    saved_all = saved_settings(out)
    saved = {**saved_all.get("safety", {}), **saved_all.get("train", {})}
    batch_obs, batch_set = _saved_batch(saved_all)

    def pick(name: str) -> Any:
        value = getattr(args, name)
        if value is not None:
            return value
        return saved[name] if name in saved else budget[name]

    if args.experiment not in ("risk", "safety") and args.risks:
        raise UserError(f"--risks is for the risk and safety experiments, not {args.experiment}")
    if args.experiment not in ("variants", "safety") and args.variants:
        raise UserError(
            f"--variants is for the variants and safety experiments, not {args.experiment}"
        )
    if len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
        raise UserError(f"--seeds must be distinct integers >= 0, got {args.seeds}")
    if args.experiment == "variants":
        variants = args.variants or list(VARIANTS)
    else:
        variants = args.variants or ["qtopt", "q2r"]
    risks = []
    if args.experiment in ("risk", "safety"):
        risks = [canonical_risk(r) for r in (args.risks or budget["risks"] or RISKS)]
    from q2opt.recipe import env_recipe  # lazily: it imports torch

    if args.experiment == "batch_rl":
        obs_mode = args.obs_mode or batch_obs
    else:
        obs_mode = args.obs_mode or saved.get("obs_mode")
    obs_mode = obs_mode or env_recipe(ENV_ID).env_kwargs["obs_mode"]
    pretrain, warm_set = _pretrain_config(
        args, saved_all.get("train"), budget, obs_mode, pick("image_size")
    )
    saved_set = batch_set if args.experiment == "batch_rl" else saved.get("set")
    # the budget's settings after the warm start's, so that --quick's 30 scripted steps and
    # learning from step 20 override the warm start's 0 and 0 (its dataset is still loaded)
    if args.set is not None:
        given = [*warm_set, *budget["set"], *args.set]
        settings, by_variant = recipe_settings(given), recipe_by_variant(given)
    elif saved_set:  # an --out's runs: what they were made with
        settings, by_variant = saved_set, saved.get("by_variant", {})
    else:
        given = [*warm_set, *budget["set"]]
        settings, by_variant = recipe_settings(given), recipe_by_variant(given)
    return Config(
        experiment=args.experiment,
        out=out,
        seeds=list(args.seeds),
        quick=args.quick,
        jobs=args.jobs,
        dry_run=args.dry_run,
        obs_mode=obs_mode,
        timesteps=pick("timesteps"),
        image_size=pick("image_size"),
        eval_freq=pick("eval_freq"),
        eval_episodes=pick("eval_episodes"),
        test_episodes=pick("test_episodes"),
        objects=pick("objects"),
        attempts=pick("attempts"),
        rounds=pick("rounds"),
        episodes=pick("episodes"),
        gradient_steps=pick("gradient_steps"),
        settings=settings,
        by_variant=by_variant,
        **pretrain,
        variants=list(dict.fromkeys(variants)),
        risks=list(dict.fromkeys(risks)),
    )


#: what ``export`` copies: results, not models (``*.zip``), replays (``*.pkl``) or datasets
EXPORT_SUFFIXES = (".csv", ".json", ".md", ".png", ".txt")


def export(out: Path, to: Path) -> int:
    """Copy ``out``'s results to ``to`` for sharing (a repository's docs): the files with
    ``EXPORT_SUFFIXES`` outside any ``datasets/`` or ``checkpoints/`` and outside job folders still
    running, with the absolute paths into this repository made relative to it in the text
    files (an ``out`` inside the repository leaves no path of this machine in the copy).
    Returns how many files it copied; ``plot`` works on the copy."""
    if not (out / "settings.json").is_file():
        raise UserError(f"{out} is not a reproduce.py --out (no settings.json)")
    to = Path(to)
    if to.resolve() == out.resolve() or out.resolve() in to.resolve().parents:
        raise UserError(f"--to {to} must lie outside --out {out}")
    running = {p.parent for p in out.rglob("running.pid")}
    root = str(ROOT) + os.sep  # an absolute path into the repository becomes relative to it
    copied = 0
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out)
        if (
            not path.is_file()
            or path.suffix not in EXPORT_SUFFIXES
            or "datasets" in rel.parts  # the warm start's, and batch_rl.py's (Minari files)
            or "checkpoints" in rel.parts
            or any(folder in path.parents for folder in running)
        ):
            continue
        dest = to / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".png":
            shutil.copyfile(path, dest)
        else:  # bytes: the csvs' line ends stay as they are
            dest.write_bytes(path.read_bytes().replace(root.encode(), b""))
        copied += 1
    return copied


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_worker"]:
        worker(Path(argv[1]).resolve())
        return 0
    try:
        cfg = parse_args(argv)
        if cfg.experiment == "plot":
            if not cfg.out.is_dir() or not any(
                (cfg.out / d).is_dir() for d in ("train", "acting", "safety", "batch_rl")
            ):
                raise UserError(f"no results under {cfg.out} (run an experiment first)")
            for path in report(cfg.out):
                print(f"wrote {_rel(path)}")
            return 0
        if cfg.experiment == "export":
            copied = export(cfg.out, cfg.to)
            print(f"copied {copied} files from {_rel(cfg.out)} to {_rel(cfg.to)}")
            return 0
        if cfg.experiment == "adopt":
            for run_dir in cfg.adopt:
                key, seed, folder = adopt(cfg.out, run_dir)
                print(f"adopted {label(key)} seed {seed}: {_rel(run_dir)} -> {_rel(folder)}")
            for path in report(cfg.out):
                print(f"wrote {_rel(path)}")
            return 0
        write = not cfg.dry_run
        if cfg.experiment == "batch_rl":
            check_settings(cfg.out, "batch_rl", cfg.batch_argv(), write)
        else:
            check_settings(cfg.out, "train", cfg.train_settings(), write)
        if cfg.experiment != "batch_rl":  # every training runs the safety protocol (follow_ups)
            check_settings(cfg.out, "safety", cfg.safety_settings(), write)
    except UserError as exc:
        print(f"reproduce.py: error: {exc}", file=sys.stderr)
        return 2
    previous = signal.signal(signal.SIGTERM, _interrupt)  # a kill stops the jobs, as Ctrl-C does
    try:
        ok = run_jobs(plan(cfg), cfg.jobs, cfg.out, cfg.dry_run)
    except KeyboardInterrupt:
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    if cfg.dry_run:
        return 0
    for path in report(cfg.out):
        print(f"wrote {_rel(path)}")
    if not ok:
        print(
            "reproduce.py: some jobs did not finish (see above); rerun the same command to "
            "retry them",
            file=sys.stderr,
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
