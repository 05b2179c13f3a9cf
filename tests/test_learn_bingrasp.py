"""benchmarks/learn_bingrasp.py end to end at a tiny budget: the table, the plot and the
checkpoints, also when the run is shorter than one evaluation period."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from sb3_q2opt import Q2Opt

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "learn_bingrasp.py"
TINY = [
    "--variants", "qtopt", "--image-size", "40", "--timesteps", "40", "--test-episodes", "1",
    "--threads", "1", "--no-progress",
    "--set", "exploration_steps=30", "learning_starts=20", "batch_size=8", "buffer_size=500",
]  # fmt: skip


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(_PATH), *argv], capture_output=True, text=True, timeout=300
    )


def test_a_run_shorter_than_one_evaluation_still_writes_its_table_plot_and_checkpoints(tmp_path):
    out = tmp_path / "run"
    proc = _run("--eval-freq", "1000", "--checkpoint-freq", "20", "--out", str(out), *TINY)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "results.md").is_file() and (out / "learning_curves.png").is_file()
    assert not (out / "qtopt" / "eval.csv").exists()  # no evaluation ran
    saved = sorted(p.name for p in (out / "qtopt" / "checkpoints").iterdir())
    assert saved == ["rl_model_20_steps.zip", "rl_model_40_steps.zip"]
    model = Q2Opt.load(out / "qtopt" / "checkpoints" / "rl_model_40_steps.zip")
    assert model.num_timesteps == 40


def test_a_negative_checkpoint_frequency_is_one_line_and_writes_nothing(tmp_path):
    proc = _run("--checkpoint-freq", "-5", "--out", str(tmp_path / "run"), *TINY)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines()[-1].endswith("--checkpoint-freq must be >= 0 env steps, got -5")
    assert not (tmp_path / "run").exists()
