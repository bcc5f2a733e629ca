"""The README's main job (`metricrl demo`): a short run of it, and Ctrl-C leaving it resumable."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml


def test_demo_ctrl_c_stops_its_parallel_runs_with_a_checkpoint_and_a_rerun_finishes(tmp_path):
    # the default path on 2+ cores: the runs are `metricrl train` subprocesses in sessions of their own, which the
    # terminal's SIGINT does not reach; the demo must stop them with a checkpoint and wait for them
    out = tmp_path / "demo"
    args = [sys.executable, "-m", "metricrl", "demo", f"out={out}", "agents=sac", "seeds=1,2", "steps=5000",
            "log_every=500", "jobs=2"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    runs = [out / "runs" / "sac" / f"seed_{s}" for s in (1, 2)]
    deadline = time.time() + 180
    while not all((r / "train.csv").exists() for r in runs) and time.time() < deadline and p.poll() is None:
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    assert p.wait(180) == 130
    said = p.stdout.read()
    assert b"[demo] interrupted; rerun the same command" in said
    assert b"stopping 2 running run(s)" in said and b"rerun the same demo command" in said
    for run in runs:
        assert json.loads((run / "summary.json").read_text())["status"] == "preempted"
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    for run in runs:
        summary = json.loads((run / "summary.json").read_text())
        assert (summary["status"], summary["step"]) == ("finished", 5000)
        steps = [int(r["step"]) for r in csv.DictReader(open(run / "eval.csv"))]
        assert steps == sorted(set(steps)) and steps[-1] == 5000  # resumed: no row twice, none lost
    assert (out / "report" / "report.md").is_file()


def test_demo_says_what_it_trains_and_refuses_keys_it_sets_per_run(tmp_path, monkeypatch, capsys):
    # the line said "gaussian m=32, sigma=1" whatever was passed; agent=dbc made every run (runs/sac/... too)
    # a DBC run, seed=5 made seed_1..3 one run three times
    import metricrl.experiments.report as report
    import metricrl.training.trainer as trainer
    from metricrl.demo import main

    trained = []
    monkeypatch.setattr(trainer, "train", lambda cfg: trained.append(cfg) or cfg.out)
    monkeypatch.setattr(report, "main_report", lambda args: 0)
    assert main([f"out={tmp_path}", "agents=sac", "seeds=4", "steps=1000", "noise_std=8", "noise_dim=2"]) == 0
    out = capsys.readouterr().out
    assert [(c.agent["name"], c.seed, c.noise_std, c.noise_dim) for c in trained] == [("sac", 4, 8.0, 2)]
    assert "(state, gaussian m=2, sigma=8), 1000 transitions" in out
    for key, instead in (("agent=dbc", "agents="), ("seed=5", "seeds=")):
        assert main([f"out={tmp_path}", key]) == 2
        assert f"pass {instead}" in capsys.readouterr().err
    assert len(trained) == 1


FAKE = Path(__file__).resolve().parents[1] / "experiments" / "fake_train.py"


def _fake_trainer(monkeypatch, **env):
    monkeypatch.setenv("METRICRL_TRAIN_CMD", f"{sys.executable} {FAKE}")
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    import metricrl.experiments.report as report

    reported = []
    monkeypatch.setattr(report, "main_report", lambda args: reported.append(args) or 0)
    return reported


def test_demo_runs_its_runs_at_once_as_train_subprocesses_with_one_thread_each(tmp_path, monkeypatch, capsys):
    from metricrl.demo import main

    reported = _fake_trainer(monkeypatch, FAKE_TRAIN_SLEEP="3")
    assert main([f"out={tmp_path}", "agents=sac,simsr", "seeds=1", "jobs=2", "steps=1000", "noise_std=8"]) == 0
    runs = [tmp_path / "runs" / a / "seed_1" for a in ("sac", "simsr")]
    for agent, run in zip(("sac", "simsr"), runs):
        cfg = yaml.safe_load((run / "config.yaml").read_text())
        assert (cfg["agent"]["name"], cfg["seed"], cfg["steps"], cfg["noise_std"], cfg["threads"]) == \
            (agent, 1, 1000, 8, 1)
        assert json.loads((run / "summary.json").read_text())["status"] == "finished"
    # the fake trainer writes config.yaml, sleeps 3 s, then summary.json: both started before either ended
    starts = [(r / "config.yaml").stat().st_mtime for r in runs]
    ends = [(r / "summary.json").stat().st_mtime for r in runs]
    assert max(starts) < min(ends)
    assert reported and reported[0][:2] == [str(r) for r in runs]
    out, err = capsys.readouterr()
    assert "2 runs, 2 at a time (1 torch thread each" in out
    assert "[demo] transitions" in err and "2/2 runs finished" in err  # the bar over both runs' steps
    assert err.count("[demo] transitions") == 2  # not a terminal: drawn at the start and the end (runs < 30 s)


def test_demo_names_the_run_that_failed_and_its_log_and_writes_no_report(tmp_path, monkeypatch, capsys):
    from metricrl.demo import main

    reported = _fake_trainer(monkeypatch, FAKE_TRAIN_FAIL="simsr")
    assert main([f"out={tmp_path}", "agents=sac,simsr", "seeds=1,2", "jobs=2", "steps=1000"]) == 1
    err = capsys.readouterr().err
    for seed in (1, 2):
        assert f"simsr seed {seed} did not finish (failed, exit code 1)" in err
        assert str(tmp_path / "runs" / "simsr" / f"seed_{seed}" / "run.log") in err
    assert "sac seed" not in err and not reported


def test_demo_checks_every_run_and_its_jobs_before_starting_any(tmp_path, monkeypatch, capsys):
    from metricrl.demo import main

    _fake_trainer(monkeypatch)
    assert main([f"out={tmp_path}", "agents=sac,nope", "jobs=2"]) == 2
    assert "nope" in capsys.readouterr().err
    for bad in ("jobs=0", "jobs=two"):
        assert main([f"out={tmp_path}", bad]) == 2
        assert "pass a whole number of runs at a time" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_demo_in_process_ctrl_c_says_how_to_resume(tmp_path, monkeypatch, capsys):
    import metricrl.training.trainer as trainer
    from metricrl.demo import main

    def interrupted(cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "train", interrupted)
    assert main([f"out={tmp_path}", "agents=sac,simsr", "jobs=1"]) == 130
    assert "[demo] interrupted; rerun the same command" in capsys.readouterr().err


def test_run_progress_reads_train_csv_last_row_or_a_finished_summary(tmp_path):
    from metricrl.demo import run_progress

    run = tmp_path / "r"
    assert run_progress(run, 5000) == 0                       # nothing written yet
    run.mkdir()
    (run / "train.csv").write_text("step,grad_steps\n")
    assert run_progress(run, 5000) == 0                       # header only
    (run / "train.csv").write_text("step,grad_steps\n500,100\n1500,300\n")
    assert run_progress(run, 5000) == 1500
    (run / "summary.json").write_text(json.dumps({"status": "preempted", "step": 1700}))
    assert run_progress(run, 5000) == 1500                    # stopped: its rows tell how far it got
    (run / "summary.json").write_text(json.dumps({"status": "finished", "step": 5000}))
    assert run_progress(run, 5000) == 5000
