"""A tiny sweep (2 runs) through the real `python -m metricrl train`, then a report on it."""

import sys

import pandas as pd
import pytest

from metricrl.experiments.launch import launch_sweep, run_state
from metricrl.experiments.report import main_report
from metricrl.experiments.sweeps import load_sweep

from .conftest import need_submitit

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

SWEEP = """
base: {obs: state, distraction: gaussian, noise_dim: 4, task: cartpole/balance, steps: 400, num_envs: 2,
       init_steps: 100, init_updates: 10, max_episode_steps: 50, eval_every: 200, eval_episodes: 2,
       batch_size: 32, quiet: true}
grid:
  agent: [sac, simsr]
seeds: [1]
"""


def test_real_tiny_sweep(tmp_path):
    pytest.importorskip("metricrl.training.trainer")
    f = tmp_path / "real.yaml"
    f.write_text(SWEEP)
    root = tmp_path / "runs"
    runs = load_sweep(str(f)).runs(root)
    s = launch_sweep(runs, "real", root, "local", train_cmd=[sys.executable, "-m", "metricrl", "train"],
                     jobs=2, timeout=200, progress=False)
    assert s["done"] == 2, [(r.run_dir / "run.log").read_text()[-2000:] for r in runs]
    for r in runs:
        assert run_state(r.run_dir) == "finished"
        for name in ("config.yaml", "eval.csv", "train.csv", "summary.json"):
            assert (r.run_dir / name).is_file()
        # sweep runs drop their replay buffer once finished (keep_replay=false unless the sweep says otherwise)
        assert (r.run_dir / "checkpoint" / "state.pt").is_file()
        assert not (r.run_dir / "checkpoint" / "replay").exists()
    again = launch_sweep(runs, "real", root, "local", train_cmd=[sys.executable, "-m", "metricrl", "train"],
                         jobs=2, timeout=200, progress=False)
    assert again["launched"] == 0 and again["skipped"] == 2
    out = tmp_path / "rep"
    assert main_report([str(root), "--out", str(out), "--no-figures"]) == 0
    pt = pd.read_csv(out / "per_task.csv")
    assert set(pt.method) == {"sac", "simsr"} and {"return_id", "df_id"} <= set(pt.metric)


def test_ctrl_c_on_a_ray_sweep_checkpoints_its_trainers(tmp_path):
    """Ray SIGKILLs a dead worker's children: the trainers must be stopped (SIGTERM -> checkpoint) first."""
    pytest.importorskip("ray")
    import json
    import signal
    import subprocess
    import time

    f = tmp_path / "long.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance, agent: sac, steps: 200000,\n"
                 "       num_envs: 2, eval_episodes: 2, max_episode_steps: 20, init_steps: 40, init_updates: 4,\n"
                 "       batch_size: 16, quiet: true}\nseeds: [1, 2]\n")
    root = tmp_path / "runs"
    runs = load_sweep(str(f)).runs(root)
    p = subprocess.Popen([sys.executable, "-m", "metricrl", "sweep", str(f), f"root={root}", "launcher=ray",
                          "progress=false", "ray.num_cpus=2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while not all((r.run_dir / "train.csv").exists() for r in runs):
        assert time.time() < deadline and p.poll() is None, p.stdout.read().decode() if p.poll() else "slow"
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    assert p.wait(150) == 130
    assert "stopping 2 Ray task(s)" in p.stdout.read().decode()
    for r in runs:
        s = json.loads((r.run_dir / "summary.json").read_text())
        assert s["status"] == "preempted", s  # SIGTERM'd and checkpointed, not killed
        assert (r.run_dir / "checkpoint" / "state.pt").is_file()
    assert subprocess.run(["pgrep", "-f", str(root)], capture_output=True).returncode == 1  # none left


LONG = ("base: {obs: state, distraction: gaussian, task: cartpole/balance, agent: sac, steps: 200000,\n"
        "       num_envs: 2, eval_episodes: 2, max_episode_steps: 20, init_steps: 40, init_updates: 4,\n"
        "       batch_size: 16, quiet: true}\nseeds: [1]\n")


def test_a_trainer_outlives_no_local_sweep_killed_outright(tmp_path):
    """SIGKILL (or the OOM killer) on `metricrl sweep`: no handler runs, and its trainers (their own sessions)
    used to train on as orphans holding their runs' locks. The kernel now SIGTERMs them: they checkpoint."""
    import json
    import signal
    import subprocess
    import time

    f = tmp_path / "long.yaml"
    f.write_text(LONG)
    root = tmp_path / "runs"
    (run,) = load_sweep(str(f)).runs(root)
    p = subprocess.Popen([sys.executable, "-m", "metricrl", "sweep", str(f), f"root={root}", "jobs=1",
                          "progress=false"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (run.run_dir / "train.csv").exists():
        assert time.time() < deadline and p.poll() is None, "the trainer did not start"
        time.sleep(0.2)
    p.send_signal(signal.SIGKILL)
    p.wait()
    deadline = time.time() + 60
    while subprocess.run(["pgrep", "-f", str(root)], capture_output=True).returncode == 0:
        assert time.time() < deadline, "the trainer trains on without its launcher"
        time.sleep(0.2)
    s = json.loads((run.run_dir / "summary.json").read_text())
    assert s["status"] == "preempted", s
    assert (run.run_dir / "checkpoint" / "state.pt").is_file()


def test_a_trainer_under_a_forking_wrapper_is_not_mistaken_for_an_orphan(tmp_path):
    """train_cmd="timeout 3600 python -m metricrl train": the trainer's parent is `timeout`, not the launcher,
    and a trainer told to die with its launcher stopped itself at once (exit 143) on every run."""
    from metricrl.experiments.launch import DEFAULT_TRAIN_CMD, execute

    out = tmp_path / "run"
    cmd = ["timeout", "600", *DEFAULT_TRAIN_CMD, "obs=state", "task=cartpole/balance", "steps=100", "num_envs=2",
           "eval_every=100", "eval_episodes=1", "max_episode_steps=20", "init_steps=40", "init_updates=2",
           "batch_size=16", "quiet=true", f"out={out}"]
    rc = execute(cmd, out, die_with_parent=True)
    assert rc == 0, (out / "run.log").read_text()[-2000:]
    assert run_state(out) == "finished"


def test_a_slurm_time_out_signal_reaches_the_trainer_and_it_still_checkpoints(tmp_path):
    """At a time-out Slurm sends submitit's SIGUSR2 to every process of the job step, the trainer included. It
    killed the trainer on the spot (its default action), before TrainJob.checkpoint() could SIGTERM it: the work
    since its last checkpoint was lost and the requeued job resumed from there."""
    need_submitit()
    import json
    import os
    import signal
    import threading
    import time

    from metricrl.experiments.launch import TrainJob, build_command

    f = tmp_path / "long.yaml"
    f.write_text(LONG)
    (run,) = load_sweep(str(f)).runs(tmp_path / "runs")
    job = TrainJob(build_command(run), str(run.run_dir))
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("rc", job()))
    t.start()
    deadline = time.time() + 120
    while not (run.run_dir / "train.csv").exists():
        assert time.time() < deadline and t.is_alive(), "the trainer did not start"
        time.sleep(0.2)
    os.kill(job._proc.pid, signal.SIGUSR2)  # Slurm's step signal; submitit's handler then calls checkpoint()
    time.sleep(1.0)
    assert job._proc.poll() is None, f"the time-out signal killed the trainer (rc {job._proc.poll()})"
    delayed = job.checkpoint()
    t.join(60)
    assert result["rc"] == 143 and delayed.function.cmd == job.cmd
    s = json.loads((run.run_dir / "summary.json").read_text())
    assert s["status"] == "preempted" and s["step"] > 0, s
    assert (run.run_dir / "checkpoint" / "state.pt").is_file()
