"""The README's main job (`metricrl demo`): a short run of it, and Ctrl-C leaving it resumable."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time


def test_demo_ctrl_c_stops_with_a_checkpoint_and_a_rerun_finishes(tmp_path):
    out = tmp_path / "demo"
    args = [sys.executable, "-m", "metricrl", "demo", f"out={out}", "agents=sac", "seeds=1", "steps=5000", "log_every=500",
            "threads=1"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    run = out / "runs" / "sac" / "seed_1"
    deadline = time.time() + 120
    while not (run / "train.csv").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    assert p.wait(120) == 130
    assert b"[demo] interrupted; rerun the same command" in p.stdout.read()
    assert json.loads((run / "summary.json").read_text())["status"] == "preempted"
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"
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
