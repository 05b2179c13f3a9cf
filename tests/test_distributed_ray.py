"""The distributed run on a local Ray instance (one per module): a smoke run with exact accounting,
each role killed mid-run, a crashing env, resume, a `ray start --head` cluster by address, and
the one-line errors. ReachEnv, vector observations: the point is the system, not the learning."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import ray  # a test dependency (the "test" extra): the distributed mode is tested, never skipped
from conftest import FAST, REACH_ID
from stable_baselines3.common.callbacks import BaseCallback

from sb3_q2opt import Q2Opt
from sb3_q2opt.distributed import DistributedQ2Opt, EpisodeDatabase
from sb3_q2opt.distributed.actors import checkpoint_path
from sb3_q2opt.distributed.ray_driver import DATASET_ID, _Actors, _Startup, init_ray

# one worker runs this module (pytest -n 2 --dist loadgroup): one local Ray instance for all of it
pytestmark = pytest.mark.xdist_group("ray")

SETTINGS = {
    **{k: v for k, v in FAST.items() if k != "seed"},
    "buffer_size": 300,
    "learning_starts": 20,
    "exploration_steps": 50,
    "variant": "q2f",
}


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    init_ray(None, num_cpus=6, object_store_memory=2 * 1024**3, log_to_driver=False)
    yield
    ray.shutdown()


#: what every progress line names (as in test_distributed_logic.py)
LINE_FIELDS = ("env steps/s", "gradient steps/s", "samples/insert", "weights lag", "restarts")


def _run(tmp_path, **kwargs):
    settings = {**SETTINGS, **kwargs.pop("settings", {})}
    kwargs.setdefault("env_kwargs", {"max_steps": 2})
    return DistributedQ2Opt(
        "MlpPolicy",
        REACH_ID,
        seed=0,
        run_dir=str(tmp_path / "run"),
        checkpoint_every=50,
        weight_sync_steps=10,
        **kwargs,
        **settings,
    )


def _database(run):
    spec = run.spec
    model = run._check.model
    return EpisodeDatabase(
        DATASET_ID,
        spec.observation_space,
        spec.action_space,
        model.observation_space,
        data_path=os.path.join(run.run_dir, "datasets"),
    )


def _check_accounting(run):
    stats = run.stats
    assert stats["inserted"] == stats["database_steps"] == run.num_timesteps
    ids = _database(run).episode_ids()
    assert len(ids) == len(set(ids)) == stats["database_episodes"]
    return ids


class KillInTurn(BaseCallback):
    """Kill one actor of each role of the running ``run``, one role after the other, the next
    ``every`` env steps after the last (Ray restarts each); the learner only once it has written
    a checkpoint (it starts beside the collectors, which may run ahead of it by the rate
    limiter's slack). One run survives all four losses, so the system is started once."""

    def __init__(self, run, roles, first: int = 100, every: int = 100):
        super().__init__()
        self.run, self.roles, self.due_at = run, list(roles), first
        self.every, self.killed_at = every, {}

    def _on_step(self) -> bool:
        if not self.roles or self.run.num_timesteps < self.due_at:
            return True
        role = self.roles[0]
        if role == "learner" and not checkpoint_path(self.run.run_dir).is_file():
            return True
        actor = self.run.actors[role]
        ray.kill(actor[0] if isinstance(actor, list) else actor, no_restart=False)
        self.killed_at[self.roles.pop(0)] = self.run.num_timesteps
        self.due_at = self.run.num_timesteps + self.every
        return True


def test_smoke_two_collectors_accounting_recycling_and_an_ordinary_model(tmp_path):
    # the collectors' processes are also restarted every 40 episodes (planned, not faults):
    # about 100 episodes each, so each one acts in three processes
    run = _run(tmp_path, collectors=2, bellman_updaters=1, restart_collectors_every=40)
    lines: list[str] = []
    model = run.learn(400, log_interval=1e9, progress_lines=lines.append)
    stats = run.stats
    assert run.num_timesteps >= 400 and model.num_timesteps == run.num_timesteps
    assert stats["gradient_steps"] > 50 and stats["weights_version"] > 3
    ids = _check_accounting(run)  # every acknowledged episode exactly once, across recycles
    assert {c for c, _, _ in ids} == {0, 1}  # both collectors' episodes arrived
    assert stats["collector_recycles"] >= 2 and stats["restarts_collector"] == 0
    assert stats["incarnations"]["collector-0"] >= 2
    assert len({inc for c, inc, _ in ids if c == 0}) >= 3  # new processes, new episode ids
    per_process = {}
    for c, inc, _ in ids:
        per_process[c, inc] = per_process.get((c, inc), 0) + 1
    assert max(per_process.values()) <= 40 + 1  # at most one call's episodes past N
    achieved = stats["sampled"] / stats["inserted"]
    assert 0.5 * run.limiter.samples_per_insert < achieved < 1.5 * run.limiter.samples_per_insert
    model.save(tmp_path / "model")
    loaded = Q2Opt.load(tmp_path / "model")
    obs = np.zeros((3, 3), np.float32)
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
    # the last progress line (at the end, whatever the interval) names the live numbers
    last = lines[-1]
    assert last.startswith(f"DistributedQ2Opt: {run.num_timesteps}/400 env steps")
    for field in (*LINE_FIELDS, "collectors", "updaters", "episodes"):
        assert field in last


def test_each_killed_role_restarts_and_loses_at_most_what_the_table_says(tmp_path):
    # one run, each role killed in turn (DESIGN.md's table of what a loss may cost): a collector
    # comes back as a new incarnation with new episode ids, an updater and the learner restart
    # (the learner from its last checkpoint), the replay is rebuilt from the episode database
    run = _run(tmp_path, collectors=2, bellman_updaters=2)
    kill = KillInTurn(run, ["collectors", "updaters", "learner", "replay"])
    run.learn(620, callback=kill, log_interval=1e9)
    assert list(kill.killed_at) == ["collectors", "updaters", "learner", "replay"], kill.killed_at
    assert run.num_timesteps >= 620
    stats = run.stats
    _check_accounting(run)  # exactly once: nothing acknowledged was lost or doubled
    assert stats["incarnations"]["collector-0"] == 1
    assert any(inc == 1 for c, inc, _ in _database(run).episode_ids() if c == 0)
    assert stats["incarnations"]["updater-0"] == 1
    assert stats["incarnations"]["learner"] == 1
    assert stats["restored_at"] is not None and stats["restored_at"] % 50 == 0
    assert stats["gradient_steps"] > stats["restored_at"]
    assert stats["rebuilt_from_database"] > 0


def test_a_crashing_env_inside_a_collector_is_rebuilt(tmp_path):
    run = _run(tmp_path, env_kwargs={"max_steps": 2, "crash_every": 15})
    run.learn(200, log_interval=1e9)
    assert run.stats["env_errors"] >= 3
    _check_accounting(run)


def test_resume_continues_counts_weights_and_replay(tmp_path):
    first = _run(tmp_path)
    first.learn(200, log_interval=1e9)
    steps, grads = first.num_timesteps, first.stats["gradient_steps"]
    first.model.save(tmp_path / "first")
    again = _run(tmp_path)
    model = again.learn(400, log_interval=1e9)
    assert again.stats["rebuilt_from_database"] == first.stats["database_episodes"]
    assert again.num_timesteps >= 400 and again.stats["gradient_steps"] > grads
    ids = _check_accounting(again)
    assert len(ids) > first.stats["database_episodes"] and again.num_timesteps > steps
    model.save(tmp_path / "resumed")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "q2opt.cli",
            "eval",
            str(tmp_path / "resumed.zip"),
            "--env",
            REACH_ID,
            "--episodes",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "success rate" in out.stdout


def test_resume_refuses_another_runs_folder(tmp_path):
    run = _run(tmp_path)
    run.learn(60, log_interval=1e9)
    other = _run(tmp_path, settings={"variant": "q2r"})
    with pytest.raises(ValueError, match="belongs to another run: its variant"):
        other.learn(100)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file").write_text("x")
    junk = DistributedQ2Opt("MlpPolicy", REACH_ID, run_dir=str(tmp_path / "junk"), **SETTINGS)
    with pytest.raises(ValueError, match="not a checkpoint of a distributed run"):
        junk.learn(100)


def test_a_cluster_started_with_ray_start_is_reached_by_address(tmp_path):
    env = {**os.environ, "RAY_worker_niceness": "0"}
    port = 6391
    # --block: this one head (and only it) stops with the process; `ray stop` would stop every
    # Ray instance of the machine, this module's own among them
    # the ray command of this interpreter's environment, also when it is not activated
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    head = subprocess.Popen(
        [
            ray_cli if os.path.exists(ray_cli) else "ray",
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=4",
            "--block",
            "--include-dashboard=false",
            "--disable-usage-stats",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        deadline = time.time() + 120
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.time() < deadline and head.poll() is None, "ray start failed"
                time.sleep(0.5)
        script = textwrap.dedent(f"""
            from sb3_q2opt.distributed import DistributedQ2Opt
            run = DistributedQ2Opt("MlpPolicy", {REACH_ID!r}, env_kwargs={{"max_steps": 2}},
                                   address="127.0.0.1:{port}", seed=0, **{SETTINGS!r})
            model = run.learn(100, log_interval=1e9)
            print("steps", run.num_timesteps, "grads", run.stats["gradient_steps"])
        """)
        out = subprocess.run(
            [sys.executable, "-c", script],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
            cwd=tmp_path,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        assert "steps 1" in out.stdout
    finally:
        head.terminate()
        head.wait(timeout=120)


def test_bad_input_gets_one_line(tmp_path):
    with pytest.raises(ValueError, match="cannot reach a Ray cluster at address='127.0.0.1:1'"):
        DistributedQ2Opt("MlpPolicy", REACH_ID, address="127.0.0.1:1", **SETTINGS)
    with pytest.raises(ValueError, match="give 'auto', 'HOST:PORT'"):
        DistributedQ2Opt("MlpPolicy", REACH_ID, address="nowhere", **SETTINGS)
    with pytest.raises(ValueError, match="bellman_updaters must be an int >= 1"):
        DistributedQ2Opt("MlpPolicy", REACH_ID, bellman_updaters=0, **SETTINGS)
    with pytest.raises(ValueError, match="NoSuchEnv-v9"):
        DistributedQ2Opt("MlpPolicy", "NoSuchEnv-v9", **SETTINGS)
    with pytest.raises(ValueError, match="restart_collectors_every"):
        _run(tmp_path, inline=True, restart_collectors_every=10)
    with pytest.raises(ValueError, match="restart_collectors_every"):
        _run(tmp_path, restart_collectors_every=0)
    assert not (tmp_path / "run").exists()


def test_large_images_put_no_actor_argument_in_the_object_store(tmp_path, capfd):
    # 136 px: one image space's bounds (2 x 55 kB) are above Ray's 100 kB, where it would put
    # the argument in the object store and log that a restart could fail (ray#53727)
    settings = {"learning_starts": 20, "exploration_steps": 50, "buffer_size": 300}
    run = DistributedQ2Opt(
        "CnnPolicy",
        REACH_ID,
        env_kwargs={"image": 136},
        run_dir=str(tmp_path / "run"),
        seed=0,
        **{**SETTINGS, **settings},
    )
    actors = _Actors(run, 1, (run.buffer_size, None, None, run.timeout), None, 0)
    try:
        assert set(_Startup(actors.named(), 300, time.perf_counter()).wait()) == set(actors.named())
    finally:
        actors.kill()
    err = capfd.readouterr().err
    assert "constructor arguments in the object store" not in err


def test_offline_bellman_updaters_label_a_dataset_for_the_learner(tmp_path):
    from sb3_q2opt import datasets

    datasets.collect(
        REACH_ID,
        env_kwargs={"max_steps": 2},
        policy="random",
        episodes=60,
        dataset_id="reach/random-v0",
        data_path=str(tmp_path),
        seed=0,
        progress_bar=False,
    )
    run = _run(tmp_path, bellman_updaters=2)
    model = run.learn_offline("reach/random-v0", 120, data_path=str(tmp_path), log_interval=1e9)
    assert run.stats["gradient_steps"] >= 120 and run.stats["episodes"] == 60
    assert model.predict(np.zeros((2, 3), np.float32), deterministic=True)[0].shape == (2, 3)


def test_q2opt_train_distributed_on_the_command_line(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "q2opt.cli",
        "train",
        "--env",
        REACH_ID,
        "--distributed",
        "--collectors",
        "2",
        "--timesteps",
        "150",
        "--exploration-steps",
        "40",
        "--learning-starts",
        "20",
        "--batch-size",
        "8",
        "--eval-freq",
        "100",
        "--eval-episodes",
        "3",
        "--final-episodes",
        "3",
        "--checkpoint-freq",
        "50",
        "--snapshot-from",
        "50",
        "--out",
        str(tmp_path / "out"),
    ]
    out = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "RAY_worker_niceness": "0"},
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "success rate" in out.stdout and (tmp_path / "out" / "model.zip").exists()
    # the learner's checkpoints from 50 env steps on, and its final model where whole episodes
    # took it past the last checkpoint, as one snapshot ensemble
    saved = sorted((tmp_path / "out" / "checkpoints").glob("q2opt_*_steps.zip"))
    assert len(saved) >= 3, saved  # 50, 100, 150
    members = re.search(r"the snapshot ensemble of (\d+) models from 50 env steps on", out.stdout)
    assert members and int(members[1]) in (len(saved), len(saved) + 1), out.stdout
    assert (tmp_path / "out" / "ensemble.zip").exists()
    # not a terminal: progress lines (no bar) with the distributed numbers
    progress = [line for line in out.stdout.splitlines() if line.startswith("DistributedQ2Opt:")]
    assert progress and all(field in progress[-1] for field in LINE_FIELDS)
    assert (tmp_path / "out" / "run" / "run.json").exists()
    bad = subprocess.run(
        [*cmd[:6], "--collectors", "0"], capture_output=True, text=True, timeout=120
    )
    assert bad.returncode == 2 and "--collectors: expected an integer >= 1" in bad.stderr
