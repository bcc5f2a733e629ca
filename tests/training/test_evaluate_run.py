"""`metricrl evaluate`: a run's checkpoint re-scored with its own or changed evaluation settings."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from metricrl.training import ConfigError, build_config, parse_overrides
from metricrl.training.evaluate_run import evaluate_run, write_result
from metricrl.training.trainer import train

TINY = ["num_envs=2", "eval_episodes=2", "max_episode_steps=10", "batch_size=16", "init_steps=40",
        "init_updates=4", "steps=40", "eval_every=40", "quiet=true", "threads=1", "replay_capacity=1000",
        "df_k=4", "checkpoint_minutes=1000", "task=cheetah/run", "obs=state", "distraction=gaussian"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("ev") / "run"
    # two evaluations (steps 40, 80): the second's episodes must not depend on the first's
    train(build_config(parse_overrides([*TINY, "steps=80", "agent=sac", f"out={out}"])))  # no feature normalisation
    return out


def test_own_settings_reproduce_the_runs_final_evaluation(run_dir):
    # the final checkpoint is the agent of the last eval row; episodes and DF draws are seeded by the step
    rows = list(csv.DictReader(open(run_dir / "eval.csv")))
    assert [r["step"] for r in rows] == ["40", "80"]
    row = evaluate_run(run_dir)
    assert row["step"] == int(rows[-1]["step"]) == 80 and row["changed"] == {}
    for key in ("return_id", "df_id", "pos_id", "neg_id"):
        assert row[key] == pytest.approx(float(rows[-1][key]), rel=1e-9), key
    assert 0 < row["pos_id"] < row["neg_id"] or row["df_id"] <= 0  # a real DF with its two scores
    assert row["df_id"] == pytest.approx((row["neg_id"] - row["pos_id"]) / (row["neg_id"] + row["pos_id"]))


def test_an_evaluation_does_not_depend_on_the_evaluations_before_it(run_dir, tmp_path):
    # same run evaluated only at its end: the step-80 row is the one of the run that also evaluated at 40
    other = tmp_path / "once"
    train(build_config(parse_overrides([*TINY, "steps=80", "eval_every=80", "agent=sac", f"out={other}"])))
    a, b = (list(csv.DictReader(open(d / "eval.csv")))[-1] for d in (run_dir, other))
    assert a["step"] == b["step"] == "80"
    for key in ("grad_steps", "return_id", "df_id", "pos_id", "neg_id"):
        assert a[key] == b[key], key


def test_changed_noise_is_recorded_and_changes_the_scores(run_dir):
    own = evaluate_run(run_dir)
    loud = evaluate_run(run_dir, {"noise_std": 8.0})
    assert loud["changed"] == {"noise_std": 8.0}
    # 32 noise dims at sigma 8 dominate the encoder's input: the positives move much further
    assert loud["pos_id"] > 2 * own["pos_id"]
    quiet_ = evaluate_run(run_dir, {"noise_std": 0.0})
    assert quiet_["pos_id"] == pytest.approx(0.0, abs=1e-6) and quiet_["df_id"] == pytest.approx(1.0)


def test_eval_seed_changes_the_episodes_deterministically(run_dir):
    a, b = evaluate_run(run_dir, eval_seed=3), evaluate_run(run_dir, eval_seed=3)
    assert a["return_id"] == b["return_id"] and a["df_id"] == b["df_id"]
    assert a["return_id"] != evaluate_run(run_dir)["return_id"]


@pytest.mark.parametrize("ov, match", [
    ({"task": "walker/walk"}, "task cannot change in an evaluation"),
    ({"seed": 2}, "seed cannot change"),
    ({"noise_std": -1.0}, "noise_std"),
    ({"distraction": "none"}, r"observations have shape \(17,\), which the agent trained with distraction=gaussian"),
])
def test_refused_settings(run_dir, ov, match):
    with pytest.raises(ConfigError, match=match):
        evaluate_run(run_dir, ov)


def test_missing_run_or_checkpoint(tmp_path):
    with pytest.raises(ConfigError, match="no config.yaml"):
        evaluate_run(tmp_path)
    (tmp_path / "config.yaml").write_text("agent: {name: sac}\n")
    with pytest.raises(ConfigError, match="no checkpoint yet"):
        evaluate_run(tmp_path)


def test_cli_prints_and_writes_json(run_dir, tmp_path):
    p = subprocess.run([sys.executable, "-m", "metricrl", "evaluate", str(run_dir), "noise_std=2", "threads=1"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "noise_std=2.0" in p.stdout and "ID  return" in p.stdout and "DF" in p.stdout
    saved = json.loads((run_dir / "evaluations" / "step80-noise_std=2.0.json").read_text())
    assert saved["changed"] == {"noise_std": 2.0} and saved["step"] == 80
    out = write_result(run_dir, saved, tmp_path / "x.json")
    assert json.loads(out.read_text()) == saved
    bad = subprocess.run([sys.executable, "-m", "metricrl", "evaluate", str(run_dir), "obs=pixels"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "obs cannot change" in bad.stderr and "Traceback" not in bad.stderr


def test_pixel_run_with_held_out_media_reproduces_id_and_ood_returns(tmp_path):
    out = tmp_path / "pix"
    args = [a for a in TINY if not a.startswith(("obs=", "distraction=", "task="))]
    train(build_config(parse_overrides([*args, "agent=sac", "task=cartpole/balance", "obs=pixels",
                                        "distraction=video_gray", "num_frames=50", f"out={out}"])))
    last = list(csv.DictReader(open(out / "eval.csv")))[-1]
    row = evaluate_run(out)
    for key in ("return_id", "return_ood", "df_id", "df_ood", "pos_ood", "neg_ood"):
        assert row[key] == pytest.approx(float(last[key]), rel=1e-9), key


def test_ctrl_c_during_evaluate_exits_130_and_writes_nothing(run_dir, monkeypatch, capsys):
    import metricrl.training.evaluate_run as E
    from metricrl import cli

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(E, "evaluate_run", interrupted)
    before = sorted((run_dir / "evaluations").glob("*")) if (run_dir / "evaluations").exists() else []
    assert cli.main(["evaluate", str(run_dir)]) == 130
    assert "interrupted; nothing was written" in capsys.readouterr().err
    after = sorted((run_dir / "evaluations").glob("*")) if (run_dir / "evaluations").exists() else []
    assert after == before
