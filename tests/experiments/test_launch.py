"""Launchers on a tiny sweep (2 runs). The train command comes from conftest.TRAIN_CMD (a fake
trainer); switching it to the real `python -m metricrl train` needs no other change."""

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from metricrl.experiments.launch import (build_command, launch_sweep, pending_runs, run_state)
from metricrl.experiments.sweeps import load_sweep, main_sweep

from .conftest import TINY, TRAIN_CMD, need_submitit

pytestmark = pytest.mark.timeout(120)

TINY_SWEEP = """
base: {obs: state, distraction: gaussian, noise_dim: 4, noise_std: 1}
grid:
  task: [cheetah/run]
  agent: [sac, simsr]
seeds: [1]
"""


@pytest.fixture
def tiny(tmp_path):
    f = tmp_path / "tiny.yaml"
    f.write_text(TINY_SWEEP)
    return load_sweep(str(f)), tmp_path / "runs"


def _check_finished(runs):
    for r in runs:
        assert run_state(r.run_dir) == "finished", (r.run_dir / "run.log").read_text()
        for name in ("config.yaml", "eval.csv", "train.csv", "summary.json", "run.log"):
            assert (r.run_dir / name).is_file(), name


def test_build_command(tiny):
    sweep, root = tiny
    r = sweep.runs(root)[0]
    cmd = build_command(r, ["python", "-m", "metricrl", "train"], threads=2)
    assert cmd[:4] == ["python", "-m", "metricrl", "train"]
    assert "agent=sac" in cmd and "seed=1" in cmd and "threads=2" in cmd and cmd[-1] == f"out={r.run_dir}"
    assert build_command(r)[:3] == [sys.executable, "-m", "metricrl"]


def test_sweep_runs_drop_their_replay_unless_the_sweep_keeps_it(tiny, tmp_path):
    sweep, root = tiny
    r = sweep.runs(root)[0]
    assert "keep_replay=false" in build_command(r)
    kept = sweep.runs(root, {"keep_replay": "true"})[0]
    assert kept.run_dir == r.run_dir  # a runtime key: the same run folder (and hash) either way
    assert "keep_replay=true" in build_command(kept) and "keep_replay=false" not in build_command(kept)
    f = tmp_path / "keep" / "tiny.yaml"  # the same stem: the same group folder
    f.parent.mkdir()
    f.write_text(TINY_SWEEP.replace("noise_std: 1}", "noise_std: 1, keep_replay: true}"))
    in_file = load_sweep(str(f)).runs(root)[0]
    assert in_file.run_dir == r.run_dir and "keep_replay=false" not in build_command(in_file)


def test_local_says_when_its_runs_ask_for_more_threads_than_cores(tiny, monkeypatch, capsys):
    from metricrl.experiments import launch as L

    sweep, root = tiny
    runs = sweep.runs(root, TINY)  # 2 runs
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    L.launch_local(runs, train_cmd=TRAIN_CMD, threads=2, jobs=2, progress=False)
    assert "2 runs at a time x threads=2 is more threads than this machine's 2 cores" in capsys.readouterr().err
    for threads, jobs in ((1, 2), (2, 1), (1, 5), (1, "auto")):  # 5 jobs, but only 2 runs
        L.launch_local(runs, train_cmd=TRAIN_CMD, threads=threads, jobs=jobs, progress=False)
        assert "more threads" not in capsys.readouterr().err



@pytest.mark.parametrize("kw, match", [
    (dict(launcher="pbs"), "launcher='pbs'; choose one of local, slurm, ray"),
    (dict(jobs=0), "jobs=0: expected 'auto' or an integer >= 1"),        # ran one at a time, silently
    (dict(jobs="many"), "jobs='many': expected 'auto' or an integer"),    # int()'s 'invalid literal'
    (dict(threads=0), "threads=0: expected an integer >= 1"),
    (dict(timeout=-1), "timeout=-1: expected None or a number of seconds > 0"),
    (dict(max_runs=-2), "max_runs=-2: expected None"),
])
def test_launch_sweep_from_python_names_a_bad_argument_before_reading_the_runs(tiny, kw, match):
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    with pytest.raises(ValueError, match=match):
        launch_sweep(runs, "tiny", root, train_cmd=TRAIN_CMD, progress=False, **kw)
    assert not any(root.rglob("config.yaml")) and not (root / "tiny" / "sweep_summary.json").exists()


def test_local_idempotent_and_resume(tiny, capsys):
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    assert (s["done"], s["failed"], s["skipped"], s["resumed"]) == (2, 0, 0, 0)
    _check_finished(runs)
    assert json.loads((root / "tiny" / "sweep_summary.json").read_text())["done"] == 2
    # second launch: nothing runs
    s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    assert (s["launched"], s["skipped"]) == (0, 2)
    # delete one summary: only that one reruns, as a resume
    (runs[1].run_dir / "summary.json").unlink()
    assert [r.run_dir for r in pending_runs(runs)] == [runs[1].run_dir]
    s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    assert (s["launched"], s["done"], s["resumed"], s["skipped"]) == (1, 1, 1, 1)
    assert (runs[1].run_dir / "resumes.txt").is_file() and not (runs[0].run_dir / "resumes.txt").exists()
    out = capsys.readouterr().out
    assert "1 done, 0 failed, 1 resumed, 1 skipped" in out


def test_a_run_whose_trainer_holds_its_lock_is_not_launched_again(tiny, capsys):
    import fcntl

    from metricrl.experiments.launch import is_busy

    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    runs[0].run_dir.mkdir(parents=True)
    assert not is_busy(runs[0].run_dir)  # no lock file yet
    with open(runs[0].run_dir / ".lock", "a+") as held:  # what a running `metricrl train` holds
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert is_busy(runs[0].run_dir) and not is_busy(runs[1].run_dir)
        assert [r.run_dir for r in pending_runs(runs)] == [runs[1].run_dir]
        s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
        assert (s["launched"], s["done"], s["failed"], s["busy"]) == (1, 1, 0, 1)
        assert s["busy_runs"] == [str(runs[0].run_dir)]
        assert "1 busy (a trainer is running in them" in capsys.readouterr().out
    assert not is_busy(runs[0].run_dir)  # released: the next launch takes it
    s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    assert (s["launched"], s["done"], s["busy"], s["skipped"]) == (1, 1, 0, 1)


def test_ctrl_c_while_waiting_on_slurm_says_the_jobs_keep_running(tiny, monkeypatch, capsys):
    need_submitit()
    from metricrl.experiments import launch as L

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(L.slurm, "_wait_submitit", interrupted)
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    with pytest.raises(KeyboardInterrupt):
        L.launch_slurm(runs, train_cmd=TRAIN_CMD, timeout=60, progress=False,
                       options={"cluster": "local", "time": 5, "mem_gb": 1}, folder=root / ".submitit")
    err = capsys.readouterr().err   # submitit's local jobs are processes here: `scancel <pid>` meant nothing
    assert "2 job(s) that submitit started on this machine may keep running (pids " in err and "kill <pid>" in err
    assert "scancel" not in err
    with pytest.raises(KeyboardInterrupt):
        L.launch_slurm(runs, train_cmd=TRAIN_CMD, timeout=60, progress=False,
                       options={"cluster": "debug", "time": 5, "mem_gb": 1}, folder=root / ".submitit")
    err = capsys.readouterr().err   # debug: the jobs ran in this process, which the signal stopped
    assert "nothing keeps running" in err and "scancel" not in err


def test_a_trainer_that_fails_before_its_summary_is_not_told_to_just_rerun():
    from metricrl.experiments.launch.runs import _why_failed

    assert "a rerun fails the same way until its cause is fixed" in _why_failed(1, "partial")
    for rc in (-9, 124, 130, 143, None):   # stopped from outside: a rerun resumes
        assert "rerun the sweep to resume" in _why_failed(rc, "partial", timeout=5), rc


def test_launchers_that_cannot_start_fail_with_the_fix_and_exit_2(tiny, monkeypatch, capsys):
    from metricrl.experiments import launch as L

    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    monkeypatch.setattr(shutil, "which", lambda name: None)  # a machine without sbatch
    with pytest.raises(L.LaunchError, match="no Slurm.*slurm.cluster=local"):
        launch_sweep(runs, "tiny", root, "slurm", train_cmd=TRAIN_CMD, progress=False)
    assert not any(r.run_dir.exists() for r in runs)  # nothing ran quietly on this machine instead
    rc = main_sweep([str(sweep.path), f"root={root}", "launcher=slurm", f"train_cmd={' '.join(TRAIN_CMD)}"])
    assert rc == 2 and "no Slurm" in capsys.readouterr().err

    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("a Ray instance is running in this process")

    def no_cluster(*a, **k):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "init", no_cluster)
    with pytest.raises(L.LaunchError, match=r"ray.address=auto .*ray start --head"):
        launch_sweep(runs, "tiny", root, "ray", train_cmd=TRAIN_CMD, progress=False, options={"address": "auto"})


def test_failure_does_not_stop_others(tmp_path):
    f = tmp_path / "f.yaml"
    f.write_text(TINY_SWEEP + "include:\n  - {task: walker/walk, agent: dbc, fake_fail: true}\n")
    sweep = load_sweep(str(f))
    runs = sweep.runs(tmp_path / "runs", TINY)
    assert len(runs) == 3
    s = launch_sweep(runs, "f", tmp_path / "runs", "local", train_cmd=TRAIN_CMD, jobs=1, timeout=60,
                     progress=False)
    assert (s["done"], s["failed"]) == (2, 1)
    assert s["failed_runs"][0]["run_dir"] == str(runs[2].run_dir) and s["failed_runs"][0]["rc"] == 1
    assert "fake train dbc" in (runs[2].run_dir / "run.log").read_text()


def test_a_trainer_killed_outright_is_reported_killed_with_the_fix_not_running(tmp_path, capsys):
    # its summary.json still says "running" (written at its last checkpoint) but no trainer holds the run
    f = tmp_path / "f.yaml"
    f.write_text(TINY_SWEEP + "include:\n  - {task: walker/walk, agent: dbc, fake_kill: true}\n")
    runs = load_sweep(str(f)).runs(tmp_path / "runs", TINY)
    s = launch_sweep(runs, "f", tmp_path / "runs", "local", train_cmd=TRAIN_CMD, jobs=1, timeout=60,
                     progress=False)
    assert (s["done"], s["failed"]) == (2, 1)
    assert s["failed_runs"][0]["status"] == "killed" and s["failed_runs"][0]["rc"] == -9
    out = capsys.readouterr().out
    assert "FAILED (killed by signal 9; status killed: the trainer died without writing its status" in out
    assert "rerun the sweep to resume" in out and "status=running" not in out
    assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "steps=1000", "dry_run=true",
                       f"train_cmd={' '.join(TRAIN_CMD)}"]) == 0
    dry = capsys.readouterr().out
    assert f"[killed  |launch] {runs[2].run_dir}" in dry and "(2 finished; 1 killed)" in dry, dry


def test_a_trainer_that_exits_with_an_error_over_a_stale_running_summary_is_not_called_killed():
    from metricrl.experiments.launch.runs import _outcome
    import tempfile

    d = Path(tempfile.mkdtemp())
    (d / "summary.json").write_text(json.dumps({"status": "running", "step": 10}))   # from a run killed before

    class R:
        run_dir = d

    assert _outcome(R, None, True).status == "killed" and _outcome(R, -9, True).status == "killed"
    assert _outcome(R, 2, True).status == "running"   # a ConfigError on resume: rerunning would not help


def test_dry_run_counts_the_runs_by_state(tmp_path, capsys):
    f = tmp_path / "f.yaml"
    f.write_text(TINY_SWEEP + "include:\n  - {task: walker/walk, agent: dbc, fake_fail: true}\n"
                 "  - {task: walker/walk, agent: mico}\n")
    runs = load_sweep(str(f)).runs(tmp_path / "runs", TINY)
    launch_sweep(runs[:3], "f", tmp_path / "runs", "local", train_cmd=TRAIN_CMD, jobs=1, timeout=60, progress=False)
    capsys.readouterr()
    assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "steps=1000", "dry_run=true",
                       f"train_cmd={' '.join(TRAIN_CMD)}"]) == 0  # the fake trainer's keys: no config check
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == "4 runs in sweep 'f' (2 finished; 1 failed, 1 new); would launch 2 with launcher=local", last


def test_cli_local(tiny, capsys):
    sweep, root = tiny
    cmd = " ".join(TRAIN_CMD)
    rc = main_sweep([str(sweep.path), f"root={root}", "launcher=local", "jobs=2", "steps=1000",
                     f"train_cmd={cmd}", "progress=false", "timeout=60"])
    assert rc == 0
    _check_finished(sweep.runs(root, TINY))
    assert "2 done" in capsys.readouterr().out


def test_slurm_through_submitit_local(tiny):
    need_submitit()
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs, "tiny", root, "slurm", train_cmd=TRAIN_CMD, timeout=60, progress=False,
                     options={"cluster": "local", "time": 5, "mem_gb": 1, "gpus": 0, "partition": "x",
                              "array_parallelism": 2})
    assert (s["done"], s["failed"]) == (2, 0), s
    _check_finished(runs)
    assert (root / "tiny" / ".submitit").is_dir()


def test_submitit_checkpoint_resubmits_same_command(tmp_path):
    submitit = need_submitit()
    from metricrl.experiments.launch import TrainJob

    job = TrainJob(["echo", "hi"], str(tmp_path / "r"), 1, 10)
    # how submitit's job environment decides to requeue on time-out / pre-emption, and what it requeues
    assert hasattr(job, "checkpoint")
    delayed = submitit.helpers.DelayedSubmission(job)._checkpoint_function()
    assert isinstance(delayed, submitit.helpers.DelayedSubmission)
    assert delayed.function.cmd == ["echo", "hi"] and delayed.function.run_dir == str(tmp_path / "r")


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    import os

    ray = pytest.importorskip("ray")
    here = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("raylet_cwd"))  # the workers' working directory, as `ray start` run elsewhere
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    finally:
        os.chdir(here)
    yield ray
    ray.shutdown()


def test_ray_local_cluster(tiny, ray_cluster):
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs, "tiny", root, "ray", train_cmd=TRAIN_CMD, timeout=60, progress=False,
                     options={"num_cpus_per_run": 1, "num_gpus_per_run": 0})
    assert (s["done"], s["failed"]) == (2, 0), s
    _check_finished(runs)
    assert ray_cluster.is_initialized()  # an existing cluster is not shut down by the launcher


def test_ray_refuses_runs_larger_than_its_cluster_instead_of_queueing_them_forever(tiny, ray_cluster):
    """threads=4 on a 2-CPU local cluster (ray.num_cpus_per_run defaults to threads) hung silently."""
    from metricrl.experiments.launch import LaunchError, check_launcher_options

    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    for opts, match in (({"num_cpus_per_run": 4}, r"asks Ray for 4 CPU\(s\) .* the local Ray cluster has 2"),
                        ({"num_gpus_per_run": 1}, r"asks Ray for 1 GPU\(s\) .* has 0: no run would ever start")):
        with pytest.raises(LaunchError, match=match):
            launch_sweep(runs, "tiny", root, "ray", train_cmd=TRAIN_CMD, timeout=60, progress=False, options=opts)
    assert not any(Path(r.run_dir).exists() for r in runs)
    with pytest.raises(LaunchError, match="raise ray.num_cpus"):   # the dry run's pre-check, before any Ray
        check_launcher_options("ray", {"num_cpus": "2"}, threads=4)
    check_launcher_options("ray", {"num_cpus": "4"}, threads=4)
    check_launcher_options("ray", {"address": "auto"}, threads=64)  # a remote cluster: checked once connected


def test_a_stop_signal_keeps_its_name_when_ray_turns_it_into_a_plain_keyboardinterrupt():
    from metricrl.experiments import launch as L
    from metricrl.experiments.sweeps import _signals_as_ctrl_c

    with _signals_as_ctrl_c():
        assert L.runs._stop_label(KeyboardInterrupt()) == "Ctrl-C"
        L.Stopped("SIGTERM")                     # what the handler raises, inside ray.wait
        assert L.runs._stop_label(KeyboardInterrupt()) == "SIGTERM"   # it printed 'Ctrl-C: stopping 1 Ray task(s)'
    with _signals_as_ctrl_c():                   # the next sweep starts afresh
        assert L.runs._stop_label(KeyboardInterrupt()) == "Ctrl-C"


def test_ray_runs_a_relative_root_where_the_sweep_was_started(tiny, ray_cluster, monkeypatch):
    """A worker's working directory is its raylet's, not the driver's: root=runs must still mean ./runs here."""
    sweep, root = tiny
    monkeypatch.chdir(root.parent)
    runs = sweep.runs("runs", TINY)
    s = launch_sweep(runs, "tiny", "runs", "ray", train_cmd=TRAIN_CMD, timeout=60, progress=False,
                     options={"num_cpus_per_run": 1})
    assert (s["done"], s["failed"]) == (2, 0), s
    _check_finished([dataclasses.replace(r, run_dir=root.parent / r.run_dir) for r in runs])
    # and relative paths in the overrides (media_dir=clips, a train_cmd script) are read from here too
    for r in runs:
        assert json.loads((root.parent / r.run_dir / "summary.json").read_text())["fake_cwd"] == str(root.parent)


def test_a_slurm_job_gets_the_plugins_of_the_machine_it_was_submitted_from(tiny, monkeypatch):
    """A cluster with SBATCH_EXPORT=NONE starts jobs without the submitting shell's environment, and a job's
    working folder may be another: the job carries METRICRL_PLUGINS (absolute) itself, through a requeue too."""
    import pickle

    from metricrl.experiments.launch import TrainJob

    sweep, root = tiny
    monkeypatch.chdir(root.parent)
    monkeypatch.setenv("METRICRL_PLUGINS", "my_methods.py")
    run = sweep.runs(root, TINY)[0]
    job = pickle.loads(pickle.dumps(TrainJob(build_command(run, TRAIN_CMD), str(run.run_dir), 1, 60)))
    monkeypatch.delenv("METRICRL_PLUGINS")   # the job's node: none of it, and another working folder
    (root.parent / "node").mkdir()
    monkeypatch.chdir(root.parent / "node")
    assert job() == 0
    assert json.loads((run.run_dir / "summary.json").read_text())["fake_plugins"] == str(root.parent / "my_methods.py")
    submitit = need_submitit()
    again = submitit.helpers.DelayedSubmission(job)._checkpoint_function().function   # the requeued job
    assert again.env == {"METRICRL_PLUGINS": str(root.parent / "my_methods.py")}


def test_a_workers_own_plugins_are_kept_and_an_older_pickled_job_still_runs(tmp_path, monkeypatch):
    from metricrl.experiments.launch import TrainJob
    from metricrl.experiments.launch.runs import _env

    monkeypatch.delenv("METRICRL_PLUGINS", raising=False)
    assert _env(1, extra={"METRICRL_PLUGINS": "/a/mine.py"})["METRICRL_PLUGINS"] == "/a/mine.py"   # filled in
    monkeypatch.setenv("METRICRL_PLUGINS", "node.py")   # set by `ray start`, a runtime_env, the job's own shell
    assert _env(1, extra={"METRICRL_PLUGINS": "/a/mine.py"})["METRICRL_PLUGINS"] == "node.py"
    job = TrainJob([sys.executable, "-c", "print('hi')"], str(tmp_path / "r"), 1, 30)
    del job.__dict__["env"]   # as a job pickled by the version before is unpickled
    assert job() == 0 and "hi" in (tmp_path / "r" / "run.log").read_text()


def test_ray_trainers_get_the_sweeps_plugins_with_absolute_paths(tiny, ray_cluster, monkeypatch):
    """A Ray cluster's workers have the environment of its start, not the driver's: a METRICRL_PLUGINS set for the
    sweep never reached the trainers (a user's preset or task was unknown there), and a relative path in it
    names another file from a worker's working folder."""
    sweep, root = tiny
    monkeypatch.chdir(root.parent)
    Path("my_methods.py").write_text("# a user's presets and tasks\n")
    monkeypatch.setenv("METRICRL_PLUGINS", "my_methods.py,some_installed_module")   # after the cluster started
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs, "tiny", root, "ray", train_cmd=TRAIN_CMD, timeout=60, progress=False,
                     options={"num_cpus_per_run": 1})
    assert (s["done"], s["failed"]) == (2, 0), s
    for r in runs:
        got = json.loads((r.run_dir / "summary.json").read_text())["fake_plugins"]
        assert got == f"{root.parent / 'my_methods.py'},some_installed_module"


def _slow_sweep_with_two_runs_training(tmp_path, n_seeds):
    """A local sweep (jobs=2) of 60 s fake runs, returned once two of them have started: (process, runs)."""
    import shlex
    import subprocess
    import time

    f = tmp_path / "slow.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance, agent: sac, fake_sleep: 60}\n"
                 f"seeds: {list(range(1, n_seeds + 1))}\n")
    root = tmp_path / "runs"
    p = subprocess.Popen([sys.executable, "-m", "metricrl", "sweep", str(f), f"root={root}", "jobs=2",
                          "progress=false", f"train_cmd={shlex.join(TRAIN_CMD)}"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    runs = load_sweep(str(f)).runs(root)
    deadline = time.time() + 60
    while sum((r.run_dir / "config.yaml").exists() for r in runs) < 2 and time.time() < deadline:
        time.sleep(0.1)
    return p, runs


def test_ctrl_c_stops_a_local_sweep_without_starting_more_runs(tmp_path):
    import signal
    import subprocess
    import time

    p, runs = _slow_sweep_with_two_runs_training(tmp_path, 4)
    p.send_signal(signal.SIGINT)
    t = time.time()
    assert p.wait(30) == 130 and time.time() - t < 20  # did not wait for the 60 s runs, nor start the others
    out = p.stdout.read().decode()
    assert "stopping 2 running run(s)" in out and "interrupted; rerun the same command" in out
    assert sum(r.run_dir.exists() for r in runs) == 2
    summary = json.loads((tmp_path / "runs" / "slow" / "sweep_summary.json").read_text())
    assert summary["interrupted"] and (summary["launched"], summary["to_launch"]) == (2, 4)   # 2 started of 4
    assert subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True).returncode == 1  # none left


def test_a_trainer_of_a_killed_launcher_gets_sigterm(tmp_path):
    """METRICRL_DIE_WITH_PARENT: when the process that started the trainer dies without any handler running
    (a Ray worker SIGKILLed), the kernel sends the trainer SIGTERM (its pre-emption signal)."""
    import subprocess
    import time

    marker = tmp_path / "got_sigterm"
    child = (f"import os, signal, sys, time\n"
             f"from metricrl.cli import die_with_parent\n"
             f"signal.signal(signal.SIGTERM, lambda *a: (open({str(marker)!r}, 'w').close(), sys.exit(0)))\n"
             f"die_with_parent()\n"
             f"time.sleep(60)\n")
    launcher = (f"import os, subprocess, sys, time\n"
                f"env = dict(os.environ, METRICRL_DIE_WITH_PARENT=str(os.getpid()))\n"
                f"subprocess.Popen([sys.executable, '-c', {child!r}], env=env, start_new_session=True)\n"
                f"time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", launcher])
    time.sleep(3)  # the child has imported metricrl and asked for the signal
    parent.kill()
    parent.wait()
    deadline = time.time() + 20
    while not marker.exists() and time.time() < deadline:
        time.sleep(0.1)
    assert marker.exists()


def test_a_run_another_process_took_since_the_sweep_started_is_left_to_it(tiny):
    """Two sweeps on one root: each looks at its runs when it starts, and the other may reach a run before this
    one's turn comes. Then the run is counted busy (or skipped), not trained over nor counted as a failure."""
    import fcntl
    import threading
    import time

    f = tiny[0].path
    f.write_text(TINY_SWEEP.replace("noise_std: 1}", "noise_std: 1, fake_sleep: 2}"))
    root = tiny[1]
    runs = load_sweep(str(f)).runs(root, TINY)
    runs[1].run_dir.mkdir(parents=True)
    held = open(runs[1].run_dir / ".lock", "a+")
    stop = threading.Event()

    def other_sweep():  # takes runs[1] while the sweep trains runs[0] (jobs=1: runs[1] waits its turn)
        while not (runs[0].run_dir / "config.yaml").exists() and not stop.is_set():
            time.sleep(0.02)
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)

    t = threading.Thread(target=other_sweep)
    t.start()
    try:
        s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=1, timeout=60, progress=False)
    finally:
        stop.set()
        t.join()
        held.close()
    assert (s["launched"], s["done"], s["failed"], s["busy"]) == (2, 1, 0, 1), s
    assert s["busy_runs"] == [str(runs[1].run_dir)]
    assert not (runs[1].run_dir / "config.yaml").exists()  # not trained over the other trainer
    assert run_state(runs[0].run_dir) == "finished"


def test_a_trainer_refused_by_another_ones_lock_is_busy_not_failed(tmp_path, monkeypatch):
    """Both sweeps saw the run free at the same instant: the second trainer's lock is refused (exit 2). While the
    other trainer still holds the lock, that is the other sweep's run, not a failure of this one."""
    import fcntl

    from metricrl.experiments import launch as L

    f = tmp_path / "one.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cheetah/run, agent: sac}\nseeds: [1, 2]\n")
    runs = load_sweep(str(f)).runs(tmp_path / "runs")
    refuse = tmp_path / "refuse.py"  # exits as `metricrl train` does on a run folder whose lock is held
    refuse.write_text("import sys\nprint('another process (pid 1) is training in', sys.argv[-1]); sys.exit(2)\n")
    cmd = [sys.executable, str(refuse)]
    o = L.launch_local(runs[:1], train_cmd=cmd, jobs=1, progress=False)[0]
    assert (o.rc, o.taken) == (2, "")  # no one holds runs[0]: a plain failure
    monkeypatch.setattr(L.local, "taken", lambda run_dir: "")  # the check before the start saw the run free ...
    runs[1].run_dir.mkdir(parents=True)
    with open(runs[1].run_dir / ".lock", "a+") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)  # ... and the other sweep's trainer locked it just after
        o = L.launch_local(runs[1:], train_cmd=cmd, jobs=1, progress=False)[0]
    assert (o.rc, o.taken, o.ok) == (2, "busy", False)


def test_a_sigterm_stops_a_local_sweep_like_ctrl_c(tmp_path):
    """`kill <sweep pid>` (or a batch system's stop) must not leave its trainers running as orphans."""
    import signal
    import subprocess

    p, runs = _slow_sweep_with_two_runs_training(tmp_path, 3)
    p.send_signal(signal.SIGTERM)
    assert p.wait(30) == 130
    out = p.stdout.read().decode()
    assert "stopping 2 running run(s)" in out and "interrupted; rerun the same command" in out
    assert "\nSIGTERM: stopping 2 running run(s)" in out and "Ctrl-C: stopping" not in out   # named as what it was
    assert sum(r.run_dir.exists() for r in runs) == 2  # the third was never started
    assert subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True).returncode == 1  # none left


def test_slurm_debug_cluster_runs_the_jobs_even_with_wait_false(tiny, capsys):
    need_submitit()
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs, "tiny", root, "slurm", train_cmd=TRAIN_CMD, progress=False,
                     options={"cluster": "debug", "wait": False})
    assert (s["done"], s["submitted"], s["failed"]) == (2, 0, 0), s
    _check_finished(runs)
    assert "ignoring slurm.wait=false" in capsys.readouterr().err


def test_only_a_directly_executed_trainer_is_told_to_die_with_its_launcher():
    from metricrl.experiments.launch import DEFAULT_TRAIN_CMD, execs_trainer

    assert execs_trainer(DEFAULT_TRAIN_CMD) and execs_trainer(["/opt/venv/bin/python3.11", "-m", "metricrl", "train"])
    assert execs_trainer(["/opt/venv/bin/metricrl", "train"])
    # forking wrappers: the trainer's parent would be the wrapper, not the launcher
    assert not execs_trainer(["timeout", "3600", *DEFAULT_TRAIN_CMD])
    assert not execs_trainer(["uv", "run", "metricrl", "train"])
    assert not execs_trainer(TRAIN_CMD)


def test_a_diverged_run_is_not_relaunched_unless_asked(tiny, capsys):
    # resumed from its last checkpoint with the same seed and config, a diverged run diverges again: a rerun of
    # the sweep must not spend a run's compute on it each time, but say so (and retry_diverged=true retries)
    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    path = runs[0].run_dir / "summary.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "status": "diverged"}))
    assert pending_runs(runs) == [] and [r.run_dir for r in pending_runs(runs, retry_diverged=True)] == [
        runs[0].run_dir]
    capsys.readouterr()
    s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    assert (s["launched"], s["skipped"], s["diverged"], s["not_launched"]) == (0, 1, 1, 0)
    assert s["diverged_runs"] == [str(runs[0].run_dir)]
    assert "1 diverged before and not launched again" in capsys.readouterr().out
    s = launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False,
                     retry_diverged=True)
    assert (s["launched"], s["done"], s["diverged"]) == (1, 1, 0)
    assert json.loads(path.read_text())["status"] == "finished"


class _FakeExecutor:
    """submitit.AutoExecutor stand-in: records each array (one `batch()` block) and its memory request."""
    made: list = []

    def __init__(self, folder, cluster=None, **kw):
        self.cluster, self.params, self.arrays, self._open = cluster, {}, [], None
        _FakeExecutor.made.append(self)

    def update_parameters(self, **kw):
        self.params.update(kw)

    def batch(self):
        import contextlib

        @contextlib.contextmanager
        def cm():
            self._open = []
            yield
            self.arrays.append((self.params.get("mem_gb"), self._open))
            self._open = None
        return cm()

    def submit(self, fn):
        self._open.append(fn.run_dir)
        return type("Job", (), {"job_id": f"7_{len(self._open) - 1}"})()


def test_slurm_arrays_are_cut_to_max_array_size_and_sized_per_run_memory(tmp_path, monkeypatch):
    submitit = need_submitit()
    from metricrl.experiments import launch as L

    f = tmp_path / "mixed.yaml"
    f.write_text("grid:\n  obs: [state, pixels]\n  agent: [sac]\nbase: {task: cartpole/balance}\n"
                 "seeds: [1, 2, 3]\n")
    runs = load_sweep(str(f)).runs(tmp_path / "runs", {"distraction": "none"})
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/bin/{name}")   # a login node
    monkeypatch.setattr(submitit, "AutoExecutor", _FakeExecutor)
    _FakeExecutor.made.clear()
    out = L.launch_slurm(runs, train_cmd=TRAIN_CMD, progress=False, folder=tmp_path / "logs",
                         options={"wait": "false", "max_array_size": 2})
    assert [o.status for o in out] == ["submitted"] * 6
    ex, = _FakeExecutor.made
    assert ex.cluster == "slurm"       # not submitit's guess (it looks for srun, else runs the jobs here)
    # pixels: 1M transitions of 3x84x84 uint8 frames x (1 + 2/100 padding) ~ 21.6 GB + 6 GB for the trainer
    pixel_gb = math.ceil(1e6 * 1.02 * 3 * 84 * 84 / 1e9 + 6)
    sizes = sorted((mem, len(a)) for mem, a in ex.arrays)
    assert sizes == [(16.0, 1), (16.0, 2), (float(pixel_gb), 1), (float(pixel_gb), 2)], sizes
    submitted = sorted(str(d) for _, a in ex.arrays for d in a)
    assert submitted == sorted(str(r.run_dir) for r in runs)   # each run once


def test_slurm_mem_gb_below_a_pixel_replay_buffer_is_refused_before_submitting(tmp_path, monkeypatch):
    submitit = need_submitit()
    from metricrl.experiments import launch as L

    f = tmp_path / "px.yaml"
    f.write_text("grid:\n  agent: [sac]\nbase: {task: cartpole/balance, obs: pixels}\nseeds: [1]\n")
    runs = load_sweep(str(f)).runs(tmp_path / "runs", {"distraction": "none"})
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(submitit, "AutoExecutor", _FakeExecutor)
    _FakeExecutor.made.clear()
    with pytest.raises(L.LaunchError, match=r"slurm.mem_gb=16 is too little .* replay buffer holds 2\d\.\d GB"
                                            r".*slurm.mem_gb=2\d or more.*nothing was submitted"):
        L.launch_slurm(runs, train_cmd=TRAIN_CMD, progress=False, options={"mem_gb": 16, "wait": "false"})
    assert not any(ex.arrays for ex in _FakeExecutor.made)
    # a small replay_capacity fits
    small = load_sweep(str(f)).runs(tmp_path / "runs", {"distraction": "none", "replay_capacity": 100000})
    L.launch_slurm(small, train_cmd=TRAIN_CMD, progress=False, options={"mem_gb": 16, "wait": "false"})


def test_slurm_time_is_read_as_sbatch_reads_it():
    from metricrl.experiments.launch import LaunchError
    from metricrl.experiments.launch.options import _parse_time

    # minutes, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS (sbatch --time); seconds round up to a minute
    cases = {90: 90, "90": 90, "1:30": 2, "01:30:00": 90, "2-12": 2 * 1440 + 720, "1-00:30": 1470,
             "1-00:00:01": 1441, "24:00:00": 1440}
    assert {k: _parse_time(k) for k in cases} == cases
    for bad in ("abc", "-5", "0", "0:00:00", "1.5h", ""):
        with pytest.raises(LaunchError, match="slurm.time"):
            _parse_time(bad)


@pytest.mark.parametrize("arg,msg", [
    ("slurm.time=abc", "slurm.time='abc': expected minutes"),
    ("slurm.time=0", "must be positive"),
    ("slurm.mem_gb=lots", "slurm.mem_gb='lots': expected a number"),
    ("slurm.max_array_size=0", "slurm.max_array_size=0: expected an integer >= 1"),
    ("slurm.cluster=foo", "slurm.cluster='foo': choose slurm, local"),
    ("slurm.gpus=x", "slurm.gpus='x': expected an integer >= 0"),
    ("slurm.cpus=0", "slurm.cpus=0: expected an integer >= 1"),
    ("slurm.array_parallelism=0", "expected an integer >= 1"),
    ("slurm.max_num_timeout=-1", "expected an integer >= 0"),
    ("slurm.wait=flase", "slurm.wait='flase': expected true or false"),
])
def test_a_dry_run_refuses_the_slurm_options_a_launch_would(tiny, tmp_path, capsys, arg, msg):
    # they were checked only inside launch_slurm: a dry run said "would launch" and exit 0
    assert main_sweep([str(tmp_path / "tiny.yaml"), f"root={tmp_path / 'runs'}", "launcher=slurm", "dry_run=true",
                       arg]) == 2
    assert msg in capsys.readouterr().err


def test_a_slurm_dry_run_on_a_machine_without_sbatch_says_the_launch_would_be_refused(tiny, tmp_path, capsys,
                                                                                      monkeypatch):

    base = [str(tmp_path / "tiny.yaml"), f"root={tmp_path / 'runs'}", "launcher=slurm", "dry_run=true"]
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert main_sweep(base) == 0
    assert "warning: this machine has no Slurm (no `sbatch` on PATH)" in capsys.readouterr().err
    assert main_sweep(base + ["slurm.cluster=local"]) == 0       # runs here through submitit: nothing to say
    assert "sbatch" not in capsys.readouterr().err
    monkeypatch.setattr(shutil, "which", lambda name: "/usr/bin/" + name)   # a login node
    assert main_sweep(base) == 0
    assert "sbatch" not in capsys.readouterr().err


def test_ray_options_are_checked_and_other_launchers_keys_are_warned_about(tiny, tmp_path, capsys):
    base = [str(tmp_path / "tiny.yaml"), f"root={tmp_path / 'runs'}", "dry_run=true"]
    assert main_sweep(base + ["launcher=ray", "ray.num_cpu_per_run=2"]) == 2
    assert "unknown ray option(s): ray.num_cpu_per_run (did you mean num_cpus_per_run?)" in capsys.readouterr().err
    assert main_sweep(base + ["launcher=ray", "ray.num_cpus=abc"]) == 2
    assert "ray.num_cpus='abc': expected an integer >= 1" in capsys.readouterr().err
    assert main_sweep(base + ["launcher=ray", "ray.num_cpus=2", "ray.keep=false"]) == 0
    capsys.readouterr()
    assert main_sweep(base + ["slurm.time=90"]) == 0                       # launcher=local: said, not refused
    assert "warning: slurm.time ignored with launcher=local" in capsys.readouterr().err


def test_an_interrupted_sweep_replaces_the_previous_summary(tiny, monkeypatch):
    from metricrl.experiments import launch as L

    sweep, root = tiny
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs[:1], "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=1, timeout=60, progress=False)
    assert s["done"] == 1
    path = root / "tiny" / "sweep_summary.json"

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(L.sweep, "launch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        launch_sweep(runs, "tiny", root, "local", train_cmd=TRAIN_CMD, jobs=1, timeout=60, progress=False)
    now = json.loads(path.read_text())   # not the first invocation's "done: 1" of 1 run
    assert now["interrupted"] is True and now["total"] == 2 and now["finished"] == 1
    assert now["to_launch"] == 1 and now["launched"] == 0     # interrupted before its one trainer started


def test_importing_the_launcher_leaves_logging_handlers_and_their_streams_open():
    # `from submitit.helpers import ...` at import ran submitit's logging.config.dictConfig, which closes every
    # logging handler; absl's (set up by dm_control) then closed the stream it was made with: after a swap of
    # sys.stderr (pytest's capsys, a notebook), the demo's local runs lost the process's stderr
    code = textwrap.dedent("""
        import io, logging, sys
        from absl import logging as absl_logging
        stream = io.StringIO()
        handler = absl_logging.get_absl_handler()
        handler.python_handler.stream = stream
        logging.root.addHandler(handler)
        sys.stderr = io.StringIO()  # swapped after the handler was made
        import metricrl.experiments.launch, metricrl.demo
        print(stream.closed, "submitit" in sys.modules)
        metricrl.experiments.launch.import_submitit()  # what the slurm launcher imports it with
        logger = logging.getLogger("submitit")
        print(stream.closed, "submitit" in sys.modules, len(logger.handlers), logger.level)
        logger.warning("seen once")
        print(sys.stderr.getvalue().count("submitit WARNING"))  # its own handler; absl copies warnings too
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    # 20: INFO, submitit's default level; its warnings on stderr only
    assert out.stdout.split() == ["False", "False", "False", "True", "2", "20", "1"]


def test_the_train_cmd_environment_variable_skips_the_trainer_config_check_like_train_cmd(tmp_path, monkeypatch,
                                                                                            capsys):
    """docs: train_cmd= or METRICRL_TRAIN_CMD; a custom trainer's keys (fake_fail) are not metricrl train's."""
    import shlex

    f = tmp_path / "f.yaml"
    f.write_text(TINY_SWEEP + "include:\n  - {task: walker/walk, agent: dbc, fake_fail: true}\n")
    monkeypatch.setenv("METRICRL_TRAIN_CMD", shlex.join(TRAIN_CMD))
    assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "steps=1000", "dry_run=true"]) == 0
    assert "unknown config key" not in capsys.readouterr().err
    monkeypatch.delenv("METRICRL_TRAIN_CMD")
    assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "steps=1000", "dry_run=true"]) == 2
    assert "unknown config key 'fake_fail'" in capsys.readouterr().err


def test_a_timed_out_run_is_reported_as_a_time_out(tmp_path, capsys):
    import shlex

    f = tmp_path / "f.yaml"
    f.write_text(TINY_SWEEP.replace("agent: [sac, simsr]", "agent: [sac]"))
    assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "steps=1000", "fake_sleep=30", "timeout=2",
                       "progress=false", f"train_cmd={shlex.join(TRAIN_CMD)}"]) == 1
    out = capsys.readouterr().out
    assert "FAILED (timed out after timeout=2 s" in out and "larger timeout=" in out, out
