"""The update-time benchmark runs and prints its table (a smoke test: no timing is asserted)."""

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import bench_update  # noqa: E402


def test_state_and_pixel_tables_with_two_precisions(capsys, tmp_path):
    bench_update.main(["--presets", "sac", "simsr", "--state-iters", "1", "--state-rounds", "1", "--warm", "1",
                       "--pixel-iters", "1", "--pixel-rounds", "1", "--batch-size", "4",
                       "--precision", "fp32,bf16", "--threads", "1", "--csv", str(tmp_path / "ut.csv")])
    out = capsys.readouterr().out
    # the CSV is what `metricrl report --update-times` reads (tab:model_update_time): fp32 rows, SAC = 1
    from metricrl.experiments.report import update_time_table
    ut = update_time_table(tmp_path / "ut.csv").set_index(["obs", "method"])
    assert sorted(ut.index) == [("pixels", "sac"), ("pixels", "simsr"), ("state", "sac"), ("state", "simsr")]
    assert ut.loc[("state", "sac"), "ratio"] == 1.0 and ut.loc[("pixels", "simsr"), "paper_ratio"] == 1.75
    assert "device=cpu" in out
    assert "precision fp32" in out and "precision bf16" in out and "vs fp32" in out
    rows = re.findall(r"^(sac|simsr)\s+([\d.]+)\s+([\d.]+)", out, flags=re.M)
    assert len(rows) == 6                                   # state, pixel fp32, pixel bf16
    assert all(float(ms) > 0 for _, ms, _ in rows)
    assert [float(r) for n, _, r in rows if n == "sac"] == [1.0, 1.0, 1.0]  # ratios to SAC
