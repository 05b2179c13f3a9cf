"""benchmarks/learn_bingrasp.py end to end at a tiny budget: the table, the plot and the
checkpoints, also when the run is shorter than one evaluation period."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import grasp_gym  # noqa: F401  (BinGrasp-v1 for the tests that record a dataset)
from q2opt.cli import main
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


def test_a_run_shorter_than_one_evaluation_still_writes_its_table_plot_and_checkpoints(
    tmp_path, capsys
):
    out = tmp_path / "run"
    argv = ["--eval-freq", "1000", "--checkpoint-freq", "20", "--keep-replay", "--out", str(out)]
    proc = _run(*argv, *TINY)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "results.md").is_file() and (out / "learning_curves.png").is_file()
    assert not (out / "qtopt" / "eval.csv").exists()  # no evaluation ran
    saved = sorted(p.name for p in (out / "qtopt" / "checkpoints").iterdir())
    assert saved == ["rl_model_20_steps.zip", "rl_model_40_steps.zip"]
    model = Q2Opt.load(out / "qtopt" / "checkpoints" / "rl_model_40_steps.zip")
    assert model.num_timesteps == 40
    # each checkpoint names the env it learned on, as `q2opt train`'s do: `q2opt eval` needs no
    # --env / --image-size / --obs-mode for it
    assert model.q2opt_env["id"] == "BinGrasp-v1"
    assert model.q2opt_env["kwargs"]["image_size"] == 40
    assert model.q2opt_env["kwargs"]["object_split"] == "train"
    assert main(["eval", str(out / "qtopt" / "checkpoints" / "rl_model_40_steps.zip"),
                 "--episodes", "1", "--object-split", "test", "--threads", "1"]) == 0  # fmt: skip
    assert "image_size': 40" in capsys.readouterr().out
    # --keep-replay: what the critic was trained on, every transition of the run
    model.load_replay_buffer(out / "qtopt" / "replay_buffer.pkl")
    assert model.replay_buffer.size() == 40


def test_a_negative_checkpoint_frequency_is_one_line_and_writes_nothing(tmp_path):
    proc = _run("--checkpoint-freq", "-5", "--out", str(tmp_path / "run"), *TINY)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines()[-1].endswith("--checkpoint-freq must be >= 0 env steps, got -5")
    assert not (tmp_path / "run").exists()


def test_a_killed_resumable_run_continues_from_its_last_checkpoint(tmp_path):
    """Fault injection: SIGKILL the run after a resumable checkpoint; the same command then
    continues from it, and the finished run is as long as one never interrupted."""
    import csv
    import json
    import os
    import signal
    import time

    out = tmp_path / "run"
    argv = [
        str(_PATH), *TINY, "--timesteps", "240", "--eval-freq", "40", "--eval-episodes", "1",
        "--checkpoint-freq", "40", "--resume", "--out", str(out),
    ]  # fmt: skip
    state = out / "qtopt" / "checkpoints" / "resume.json"
    proc = subprocess.Popen(
        [sys.executable, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if state.is_file() and json.loads(state.read_text())["steps"] >= 80:
            break
        time.sleep(0.2)
    assert proc.poll() is None, (
        "the run ended before it could be killed: " + proc.stderr.read().decode()[-500:]
    )
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    at = json.loads(state.read_text())["steps"]
    replays = list((out / "qtopt" / "checkpoints").glob("*replay_buffer*.pkl"))
    assert [p.name for p in replays] == [f"rl_model_replay_buffer_{at}_steps.pkl"]  # latest only
    assert not (out / "results.md").exists()

    done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming at env step {at}" in done.stdout
    model = Q2Opt.load(out / "qtopt" / "model.zip")
    assert model.num_timesteps == 240
    with open(out / "qtopt" / "eval.csv") as fh:
        rows = list(csv.DictReader(fh))
    steps = [int(r["timesteps"]) for r in rows]
    assert steps == list(range(40, 241, 40))  # every evaluation once, none from the lost part
    walls = [float(r["wall_s"]) for r in rows]
    assert walls == sorted(walls)  # the wall clock counts from the run's start, over the resume
    assert (out / "qtopt" / "logs" / "progress_part0.csv").is_file()
    # the finished run keeps its models, not its replay or its resume marker
    assert not list((out / "qtopt" / "checkpoints").glob("*replay_buffer*.pkl"))
    assert not state.exists()
    assert (out / "results.md").is_file()


def test_a_finished_run_killed_while_scoring_is_scored_again_not_retrained(tmp_path):
    """What a kill between the end of training and the results leaves (model.zip and
    trained.json, no results): the same command scores that model, and trains nothing again; a
    --timesteps other than it was trained for is refused in one line, and nothing is deleted."""
    import hashlib
    import json

    out = tmp_path / "run"
    argv = [*TINY, "--checkpoint-freq", "20", "--resume", "--out", str(out)]
    first = _run(*argv)
    assert first.returncode == 0, first.stderr[-2000:]
    run = out / "qtopt"
    trained = json.loads((run / "trained.json").read_text())
    assert trained["steps"] == 40 and trained["train_s"] > 0
    assert not (run / "checkpoints" / "resume.json").exists()
    digest = hashlib.sha256((run / "model.zip").read_bytes()).hexdigest()
    results = json.loads((out / "results.json").read_text())["results"][0]
    for name in ("results.json", "results.md"):
        (out / name).unlink()  # as if killed while its test episodes ran

    again = _run(*argv)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "qtopt: trained to env step 40 already; scoring" in again.stdout
    assert hashlib.sha256((run / "model.zip").read_bytes()).hexdigest() == digest
    rescored = json.loads((out / "results.json").read_text())["results"][0]
    # the same model on the same episodes, and the first run's training time and curves
    assert json.dumps(rescored, sort_keys=True) == json.dumps(results, sort_keys=True)

    at = argv.index("--timesteps") + 1  # (40 is the image size too)
    longer = _run(*argv[:at], "80", *argv[at + 1 :])
    assert longer.returncode == 1
    assert longer.stderr.splitlines()[-1] == (
        f"--resume: {run} is trained to 40 env steps, fewer than --timesteps 80, and a finished "
        f"run keeps no replay to go on with; remove {run} to train it again"
    )
    shorter = _run(*argv[:at], "20", *argv[at + 1 :])
    assert shorter.returncode == 1
    assert shorter.stderr.splitlines()[-1] == (
        f"--resume: {run} is trained to 40 env steps, more than --timesteps 20; pass "
        "--timesteps 40 to score it, or another --out"
    )
    assert hashlib.sha256((run / "model.zip").read_bytes()).hexdigest() == digest


def test_resume_without_checkpoints_is_one_line(tmp_path):
    proc = _run("--resume", "--out", str(tmp_path / "run"), *TINY)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines()[-1].endswith(
        "--resume needs --checkpoint-freq N (the steps between resumable checkpoints)"
    )


def test_an_unknown_pretrain_dataset_is_one_line_before_any_work(tmp_path):
    proc = _run("--pretrain", "probe/nope-v0", "--data-path", str(tmp_path), *TINY)
    assert proc.returncode == 2 and proc.stdout == ""
    last = proc.stderr.splitlines()[-1]
    assert "--pretrain: unknown dataset 'probe/nope-v0'" in last


def test_replay_from_without_pretrain_is_one_line(tmp_path):
    proc = _run("--replay-from", "probe/some-v0", "--out", str(tmp_path / "run"), *TINY)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines()[-1].endswith(
        "--replay-from needs --pretrain DATASET (the data the critic pretrains on)"
    )
    assert not (tmp_path / "run").exists()


def test_an_unknown_replay_from_dataset_is_one_line_before_any_work(tmp_path):
    from sb3_q2opt import datasets

    datasets.collect(  # a real --pretrain dataset, so that only --replay-from is wrong
        "BinGrasp-v1",
        env_kwargs={"image_size": 40},
        episodes=1,
        dataset_id="probe/tiny-v0",
        data_path=tmp_path,
        progress_bar=False,
    )
    argv = ["--pretrain", "probe/tiny-v0", "--replay-from", "probe/nope-v0"]
    proc = _run(*argv, "--data-path", str(tmp_path), "--out", str(tmp_path / "run"), *TINY)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "--replay-from: unknown dataset 'probe/nope-v0'" in proc.stderr.splitlines()[-1]
    assert not (tmp_path / "run").exists()


def test_replay_from_starts_the_replay_while_the_critic_pretrains_on_pretrain(tmp_path):
    import json

    from sb3_q2opt import datasets

    sizes = {}
    for name, episodes, seed in (("probe/big-v0", 3, 0), ("probe/small-v0", 1, 1)):
        ds = datasets.collect(
            "BinGrasp-v1",
            env_kwargs={"image_size": 40, "obs_mode": "rgb_proprio"},
            episodes=episodes,
            dataset_id=name,
            seed=seed,
            data_path=tmp_path,
            progress_bar=False,
        )
        sizes[name] = ds.total_steps
    out = tmp_path / "run"
    argv = ["--pretrain", "probe/big-v0", "--pretrain-steps", "7"]
    argv += ["--replay-from", "probe/small-v0", "--data-path", str(tmp_path)]
    proc = _run(*argv, "--keep-replay", "--out", str(out), *TINY)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((out / "qtopt" / "pretrain.json").read_text()) == {
        "pretrain_episodes": 3,
        "replay_episodes": 1,
        "pretrain_transitions": sizes["probe/small-v0"],
    }
    model = Q2Opt.load(out / "qtopt" / "model.zip")
    model.load_replay_buffer(out / "qtopt" / "replay_buffer.pkl")
    # the small dataset's steps and the run's 40, not the big one's
    assert model.replay_buffer.size() == sizes["probe/small-v0"] + 40
    assert "replay started with 1 episodes of probe/small-v0" in (out / "results.md").read_text()
