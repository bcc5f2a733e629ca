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
