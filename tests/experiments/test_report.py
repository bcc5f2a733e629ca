import json
import math
import re
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from metricrl.experiments import paper_numbers
from metricrl.experiments import report as rp
from metricrl.experiments.launch import launch_sweep
from metricrl.experiments.sweeps import load_sweep

from .conftest import TINY, TRAIN_CMD

pytestmark = pytest.mark.timeout(120)


def make_run(d, task="cheetah/run", agent="sac", seed=1, steps=2_500_000, evals=(), status="finished",
             obs="state", distraction="gaussian", **cfg):
    """A hand-written run dir: evals = [(step, return_id, df_id[, return_ood]), ...]."""
    d.mkdir(parents=True, exist_ok=True)
    config = {"agent": {"name": agent, "feature_dim": 50}, "task": task, "obs": obs, "distraction": distraction,
              "noise_std": 1.0, "noise_dim": 32, "seed": seed, "steps": steps, **cfg}
    (d / "config.yaml").write_text(yaml.safe_dump(config))
    rows = [dict(step=s, frames=4 * s, grad_steps=s // 5, wall_time=0.0, return_id=r, return_ood=(e + [""])[0],
                 df_id=f, df_ood="", pos_id=1, neg_id=2, pos_ood="", neg_ood="") for s, r, f, *e in evals]
    pd.DataFrame(rows, columns=["step", "frames", "grad_steps", "wall_time", "return_id", "return_ood", "df_id",
                                "df_ood", "pos_id", "neg_id", "pos_ood", "neg_ood"]).to_csv(d / "eval.csv", index=False)
    if status is not None:
        (d / "summary.json").write_text(json.dumps({"status": status, "step": evals[-1][0] if evals else 0,
                                                    "budget": steps}))
    return d


def test_window_mean_and_fallback(tmp_path):
    d = make_run(tmp_path / "a", evals=[(1_900_000, 1, 0.1), (1_950_000, 2, 0.2), (2_000_000, 3, 0.3),
                                        (2_050_000, 4, 0.4), (2_100_000, 50, 0.5)])
    rec, _ = rp.load_run(d)
    assert rec.window == (1_950_000, 2_050_000) and rec.window_source.startswith("paper")
    assert rec.scores["return_id"] == pytest.approx(3.0) and rec.scores["df_id"] == pytest.approx(0.3)
    assert rec.n_points == 3 and not rec.fallback
    assert math.isnan(rec.scores["return_ood"])
    # short budget: last 5% of the budget
    d = make_run(tmp_path / "b", steps=1000, evals=[(900, 1, 0), (950, 7, 0), (1000, 9, 0)])
    rec, _ = rp.load_run(d)
    assert rec.window == (950, 1000) and rec.scores["return_id"] == pytest.approx(8.0)
    # a given window
    rec, _ = rp.load_run(d, window=(900, 950))
    assert rec.scores["return_id"] == pytest.approx(4.0) and rec.window_source == "given"
    # the run's own window= (as its summary.json used), unless --window overrides it; null = the default
    d = make_run(tmp_path / "w", steps=1000, window=[900, 950], evals=[(900, 1, 0), (950, 7, 0), (1000, 9, 0)])
    rec, _ = rp.load_run(d)
    assert rec.window == (900, 950) and rec.scores["return_id"] == pytest.approx(4.0)
    assert rec.window_source == "the run's window="
    assert rp.load_run(d, window=(1000, 1000))[0].scores["return_id"] == pytest.approx(9.0)
    d = make_run(tmp_path / "n", steps=1000, window=None, evals=[(900, 1, 0), (950, 7, 0), (1000, 9, 0)])
    assert rp.load_run(d)[0].window == (950, 1000)
    # nothing inside -> last point, flagged; unfinished flagged
    d = make_run(tmp_path / "c", steps=1000, evals=[(100, 5, 0), (200, 6, 0)], status="running")
    rec, _ = rp.load_run(d)
    assert rec.fallback and rec.scores["return_id"] == 6
    assert any("last point" in f for f in rec.flags) and any("unfinished" in f for f in rec.flags)


def _synthetic(tmp_path):
    """2 tasks x 2 methods x 3 seeds, constant returns inside the window."""
    vals = {("cheetah/run", "sac"): [100, 130, 170], ("hopper/hop", "sac"): [10, 20, 60],
            ("cheetah/run", "sac-ln"): [200, 260, 230], ("hopper/hop", "sac-ln"): [5, 5, 50]}
    for (task, agent), vs in vals.items():
        for seed, v in enumerate(vs, start=1):
            make_run(tmp_path / "runs" / task.replace("/", "-") / agent / f"seed_{seed}", task=task, agent=agent,
                     seed=seed, evals=[(1_960_000, v - 1, 0.5), (2_040_000, v + 1, 0.7)])
    return vals


def test_seed_mean_ci_and_aggregate(tmp_path):
    vals = _synthetic(tmp_path)
    records = [rp.load_run(d)[0] for d in rp.find_run_dirs([tmp_path / "runs"])]
    assert len(records) == 12
    rp.runs._label_methods(records)
    pt = rp.per_task_table(records, ["return_id"]).set_index(["task", "method"])
    for (task, agent), vs in vals.items():
        x = np.array(vs, float)
        half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
        row = pt.loc[(task, agent)]
        assert row["mean"] == pytest.approx(x.mean()) and row["ci"] == pytest.approx(half)
        assert row.n_seeds == 3
    agg = rp.aggregate_table(records, ["return_id"], "bootstrap", reps=2000).set_index("method")
    for agent in ("sac", "sac-ln"):
        tasks = [np.array(vals[(t, agent)], float) for t in ("cheetah/run", "hopper/hop")]
        assert agg.loc[agent, "mean"] == pytest.approx(np.mean([t.mean() for t in tasks]))
        assert agg.loc[agent, "iqm"] == pytest.approx(stats.trim_mean(np.concatenate(tasks), 0.25))
        # rliable's CIs against an independent numpy stratified bootstrap (the oracle)
        o = oracle_bootstrap(tasks, reps=4000)
        for col, key in (("ci_lo", "lo"), ("ci_hi", "hi"), ("iqm_lo", "iqm_lo"), ("iqm_hi", "iqm_hi")):
            width = o["hi" if "ci" in col else "iqm_hi"] - o["lo" if "ci" in col else "iqm_lo"]
            assert agg.loc[agent, col] == pytest.approx(o[key], abs=0.1 * width + 1e-9), (agent, col)
    # seed-t: per-seed average over tasks, then t-interval
    agg_t = rp.aggregate_table(records, ["return_id"], "seed-t").set_index("method")
    per_seed = (np.array(vals[("cheetah/run", "sac")]) + np.array(vals[("hopper/hop", "sac")])) / 2
    half = stats.t.ppf(0.975, 2) * per_seed.std(ddof=1) / np.sqrt(3)
    assert agg_t.loc["sac", "ci_lo"] == pytest.approx(per_seed.mean() - half)
    assert agg_t.loc["sac", "ci_hi"] == pytest.approx(per_seed.mean() + half)
    # the LN table pairs sac with sac-ln and carries the paper's numbers
    ln = rp.ln_table(rp.per_task_table(records, ["return_id"]))
    row = ln[(ln.task == "hopper/hop") & (ln.method == "sac")].iloc[0]
    assert row.R == pytest.approx(30) and row.R_ln == pytest.approx(20) and row["diff"] == pytest.approx(-10)
    assert row.paper_R == 0.1 and row.paper_R_ln == 12.4


def oracle_bootstrap(tasks, reps=4000, seed=123):
    """Independent stratified bootstrap: each task's scores resampled with replacement, percentile CIs of the
    mean of task means and of the IQM of all scores."""
    rng = np.random.default_rng(seed)
    means, iqms = [], []
    for _ in range(reps):
        s = [rng.choice(t, len(t)) for t in tasks]
        means.append(np.mean([x.mean() for x in s]))
        iqms.append(stats.trim_mean(np.concatenate(s), 0.25))
    lo, hi = np.percentile(means, [2.5, 97.5])
    ilo, ihi = np.percentile(iqms, [2.5, 97.5])
    return dict(lo=lo, hi=hi, iqm_lo=ilo, iqm_hi=ihi)


def test_ragged_mean_ci_against_an_independent_bootstrap():
    """Tasks with 5, 3 and 2 runs: the CI of the mean of task means, each task resampled on its own."""
    rng = np.random.default_rng(1)
    tasks = [rng.normal(10, 3, 5), rng.normal(0, 1, 3), rng.normal(-4, 2, 2)]
    lo, hi = rp.ragged_mean_ci(tasks, reps=4000)
    o = oracle_bootstrap(tasks, reps=4000)
    width = o["hi"] - o["lo"]
    assert lo == pytest.approx(o["lo"], abs=0.1 * width) and hi == pytest.approx(o["hi"], abs=0.1 * width)
    assert lo < np.mean([t.mean() for t in tasks]) < hi
    assert all(np.isnan(rp.ragged_mean_ci([[1.0], [2.0]], reps=100)))     # one run per task: no CI
    assert all(np.isnan(rp.ragged_mean_ci(tasks, reps=0)))


def oracle_poi(x, y):
    """P(X > Y) + P(X = Y) / 2 per task (columns), averaged over tasks."""
    return float(np.mean([(np.greater.outer(x[:, j], y[:, j]) + 0.5 * np.equal.outer(x[:, j], y[:, j])).mean()
                          for j in range(x.shape[1])]))


def test_poi_and_unequal_seeds():
    rng = np.random.default_rng(0)
    x, y = rng.normal(1, 1, (5, 3)), rng.normal(0, 1, (4, 3))
    p, lo, hi = rp.rliable_poi(x, y, reps=300)
    assert p == pytest.approx(oracle_poi(x, y)) and lo <= p <= hi and 0 <= lo and hi <= 1
    # unequal seeds across tasks: the matrix keeps the seeds common to all tasks
    mat, tasks, dropped = rp.score_matrix({"a": {1: 1.0, 2: 2.0, 3: 3.0}, "b": {1: 5.0, 2: 6.0}})
    assert tasks == ["a", "b"] and dropped == 1 and mat.tolist() == [[1.0, 5.0], [2.0, 6.0]]
    recs = [rp.RunRecord("p", t, "state", "none", "s", {}, a, {}, sd, "finished", 1, 1, (0, 1), "", 1, False,
                         {"return_id": v + (10 if a == "simsr" else 0)}, method=a)
            for a in ("sac", "simsr") for t, d in (("a", {1: 1.0, 2: 2.0, 3: 3.0}), ("b", {1: 5.0, 2: 6.0}))
            for sd, v in d.items()]
    agg = rp.aggregate_table(recs, ["return_id"], reps=200).set_index("method")
    assert agg.loc["sac", "mean"] == pytest.approx((2.0 + 5.5) / 2) and "unequal seeds" in agg.loc["sac", "flags"]
    # the mean's CI is over the same runs as the mean: each task resampled from its own runs, so task a's mean
    # takes values in [1, 3] and b's in [5, 6], the mean of the two in [3, 4.5]; the matrix (a's seeds 1, 2 only)
    # kept every resample at <= 4 (sd ~0.29 around 3.75 now: the upper end ~4.3)
    assert agg.loc["sac", "ci_lo"] <= agg.loc["sac", "mean"] <= agg.loc["sac", "ci_hi"]
    assert 3.0 <= agg.loc["sac", "ci_lo"] and 4.0 < agg.loc["sac", "ci_hi"] <= 4.5
    st = rp.aggregate_table(recs, ["return_id"], method="seed-t").set_index("method")
    # seed-t over the seeds in both tasks (1, 2): per-seed averages 3 and 4 -> mean 3.5, t-interval around it
    assert st.loc["sac", "mean"] == pytest.approx(3.5)
    assert st.loc["sac", "ci_lo"] < 3.5 < st.loc["sac", "ci_hi"] and "seed-t CI over the 2 seed(s)" in st.loc["sac", "flags"]
    poi = rp.poi_table(recs, ["return_id"], reps=100)
    assert len(poi) == 1 and poi.baseline.iloc[0] == "sac" and poi.poi.iloc[0] == pytest.approx(1.0)


def _rliable_poi_ci(x, y, reps, global_seed):
    """The CI the report computed before (rliable's own bootstrap), with the global np.random seeded: rliable 1.2
    draws its resamples from it, ignoring random_state. The global state is restored."""
    rly, rmetrics = rp.rliable_modules()
    state = np.random.get_state()
    try:
        np.random.seed(global_seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            _, ci = rly.get_interval_estimates({"p": [x, y]}, rmetrics.probability_of_improvement, reps=reps,
                                               random_state=np.random.RandomState(global_seed))
    finally:
        np.random.set_state(state)
    return tuple(float(v) for v in np.ravel(ci["p"]))


def _poi_examples():
    """(runs x tasks) pairs: continuous, integer scores (ties within and across methods), unequal run counts,
    one run on a side, identical columns."""
    rng = np.random.default_rng(5)
    out = [(rng.normal(1, 1, (5, 3)), rng.normal(0, 1, (4, 3))),
           (rng.integers(0, 4, (6, 4)).astype(float), rng.integers(0, 4, (3, 4)).astype(float)),
           (rng.integers(0, 3, (1, 5)).astype(float), rng.integers(0, 3, (7, 5)).astype(float)),
           (rng.normal(0, 1, (12, 20)), rng.normal(0.2, 1, (12, 20)))]
    x = rng.integers(0, 5, (4, 3)).astype(float)
    y = x.copy()
    y[:, 2] = rng.integers(0, 5, 4)
    return out + [(x, y), (x, x.copy())]


def test_poi_point_estimate_is_rliables_exactly():
    rmetrics = rp.rliable_modules()[1]
    for x, y in _poi_examples():
        for a, b in ((x, y), (y, x)):
            p, _, _ = rp.rliable_poi(a, b, reps=0)
            assert p == float(rmetrics.probability_of_improvement(a, b)) and p == pytest.approx(oracle_poi(a, b))


def test_poi_bootstrap_ci_matches_rliable_and_is_deterministic(monkeypatch):
    # same draws as rliable after np.random.seed(seed) (rliable's choice order, from RandomState(seed)): equal CI
    for x, y in _poi_examples()[:3] + _poi_examples()[4:5]:
        assert rp.rliable_poi(x, y, reps=200, seed=3)[1:] == _rliable_poi_ci(x, y, 200, 3)
    # several chunks of resamples give the same draws and bounds as one
    x, y = _poi_examples()[1]
    one = rp.rliable_poi(x, y, reps=500, seed=1)
    monkeypatch.setattr(rp.stats, "_POI_CHUNK", 7 * (6 + 3) * 4)   # 7 resamples per chunk, a short last one
    assert rp.rliable_poi(x, y, reps=500, seed=1) == one
    monkeypatch.undo()
    # against rliable's bootstrap with other draws (another global seed): within Monte-Carlo noise. Tolerance per
    # bound: 4 sqrt(2) sd, sd = that bound's spread over 20 seeds of our bootstrap (~0.01 at 1000 resamples): two
    # independent estimates differ with sd sqrt(2) sd, so 4 sigma of it. The exact match above is the sharp check.
    x = np.random.default_rng(7).integers(0, 6, (6, 3)).astype(float) + 0.5
    y = np.random.default_rng(8).integers(0, 6, (5, 3)).astype(float)
    p, lo, hi = rp.rliable_poi(x, y, reps=1000)
    sd = np.array([rp.rliable_poi(x, y, reps=1000, seed=s)[1:] for s in range(1, 21)]).std(axis=0, ddof=1)
    ref = _rliable_poi_ci(x, y, 1000, 2024)
    assert 0 < sd.max() < 0.03 and lo < p < hi
    assert abs(lo - ref[0]) <= 4 * math.sqrt(2) * sd[0] and abs(hi - ref[1]) <= 4 * math.sqrt(2) * sd[1]
    # deterministic: the global np.random neither matters nor is touched
    state = np.random.get_state()[1].copy()
    np.random.seed(99)
    before = np.random.get_state()[1].copy()
    assert rp.rliable_poi(x, y, reps=1000) == (p, lo, hi)
    assert (np.random.get_state()[1] == before).all() and not (before == state).all()


def _rliable_aggregate(mat, reps, global_seed, level=0.95):
    """rliable's own stratified bootstrap of (mean of task means, IQM), with the global np.random seeded (rliable
    1.2 draws its resamples from it): (point estimates, lower bounds, upper bounds)."""
    rly, rmetrics = rp.rliable_modules()
    func = lambda x: np.array([rmetrics.aggregate_mean(x), rmetrics.aggregate_iqm(x)])  # noqa: E731
    state = np.random.get_state()
    try:
        np.random.seed(global_seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = rly.get_interval_estimates({"m": mat}, func, reps=reps, confidence_interval_size=level,
                                                   random_state=np.random.RandomState(global_seed))
    finally:
        np.random.set_state(state)
    return point["m"], ci["m"][0], ci["m"][1]


def test_aggregate_bootstrap_matches_rliable_and_is_deterministic(monkeypatch):
    rng = np.random.default_rng(11)
    mats = [rng.normal(0, 1, (5, 3)), rng.integers(0, 4, (6, 4)).astype(float),   # ties: IQM's cut of equal values
            rng.normal(500, 200, (10, 20)), rng.normal(0, 1, (2, 1)), rng.normal(0, 1, (3, 7)),
            rng.normal(0, 1, (7, 1))]
    for mat in mats:
        for level in (0.95, 0.9):
            point, lo, hi = _rliable_aggregate(mat, 300, 4, level)
            out = rp.rliable_aggregate(mat, reps=300, level=level, seed=4)
            np.testing.assert_allclose([out["mean"], out["iqm"]], point, rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose([out["lo"], out["iqm_lo"]], lo, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose([out["hi"], out["iqm_hi"]], hi, rtol=1e-12, atol=1e-12)
            assert out["lo"] <= out["mean"] <= out["hi"] or mat.shape[0] < 3
    # chunks of resamples give the same draws as one; the global np.random is neither used nor touched
    mat = mats[1]
    one = rp.rliable_aggregate(mat, reps=500, seed=1)
    monkeypatch.setattr(rp.stats, "_POI_CHUNK", 7 * mat.size)                 # 7 resamples per chunk, a short last one
    state = np.random.get_state()[1].copy()
    assert rp.rliable_aggregate(mat, reps=500, seed=1) == one
    assert (np.random.get_state()[1] == state).all()
    monkeypatch.undo()
    # against an independent bootstrap (other draws): within Monte-Carlo noise
    mat = mats[2]
    ref = oracle_bootstrap([mat[:, j] for j in range(mat.shape[1])], reps=2000)
    out = rp.rliable_aggregate(mat, reps=2000)
    for k in ("lo", "hi", "iqm_lo", "iqm_hi"):
        assert out[k] == pytest.approx(ref[k], abs=0.15 * (out["hi"] - out["lo"])), k
    one_run = rp.rliable_aggregate(mat[:1], reps=100)                   # one run per task: no CI
    assert one_run["mean"] == pytest.approx(mat[0].mean()) and math.isnan(one_run["lo"])


def test_poi_edge_cases_and_memory(monkeypatch):
    x, y = _poi_examples()[0]
    p, lo, hi = rp.rliable_poi(x, y, reps=0)
    assert 0 <= p <= 1 and math.isnan(lo) and math.isnan(hi)
    p, lo, hi = rp.rliable_poi(x[:1], y[:1], reps=100)                # one run against one: no CI
    assert p == pytest.approx(oracle_poi(x[:1], y[:1])) and math.isnan(lo) and math.isnan(hi)
    p, lo, hi = rp.rliable_poi(x[:1], y, reps=100)                   # one run on one side only: a CI
    assert lo <= p <= hi
    # 12 x 12 runs x 20 tasks x 2000 resamples stays well under ~200 MB
    rng = np.random.default_rng(0)
    tracemalloc.start()
    try:
        p, lo, hi = rp.rliable_poi(rng.normal(0, 1, (12, 20)), rng.normal(0, 1, (12, 20)), reps=2000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100 * 2 ** 20 and lo < p < hi
    monkeypatch.setitem(rp.stats._RLIABLE, "mods", None)                  # as before: no rliable, no PoI
    assert all(math.isnan(v) for v in rp.rliable_poi(x, y, reps=10))


def test_t_bands_equal_per_point_t_interval():
    rng = np.random.default_rng(0)
    v = rng.normal(500, 100, (9, 60))
    v[rng.random(v.shape) < 0.4] = np.nan                 # n varies from point to point
    v[0, 5], v[2, 6] = np.inf, -np.inf                     # non-finite values are left out, as t_interval does
    v[:, 7] = np.nan                                       # n = 0: mean and half-width NaN
    v[1:, 8], v[0, 8] = np.nan, 480.0                      # n = 1: the value, half-width NaN
    v[:, 9] = 3.0                                          # constant: half-width 0
    mean, half, n = rp.t_bands(v)
    ref = [rp.t_interval(c) for c in v.T]
    assert n.tolist() == [c for *_, c in ref] and len(set(n.tolist())) >= 5 and {0, 1} <= set(n.tolist())
    np.testing.assert_allclose(mean, [a for a, _, _ in ref], rtol=1e-13, atol=0)   # NaNs must match too
    np.testing.assert_allclose(half, [b for _, b, _ in ref], rtol=1e-13, atol=0)
    assert mean[8] == v[0, 8] and np.isnan(half[8]) and np.isnan(mean[7]) and half[9] == 0
    assert rp.t_bands(v, level=0.9)[1][0] == pytest.approx(rp.t_interval(v[:, 0], level=0.9)[1], rel=1e-13)


def test_without_rliable(tmp_path, monkeypatch):
    _synthetic(tmp_path)
    monkeypatch.setitem(rp.stats._RLIABLE, "mods", None)
    monkeypatch.setitem(rp.stats._RLIABLE, "error", "ImportError: test")
    out = tmp_path / "rep"
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--metric", "return_id"]) == 0
    md = (out / "report.md").read_text()
    assert "rliable does not import" in md and not (out / "poi.csv").exists()
    agg = pd.read_csv(out / "aggregate.csv")
    assert agg["mean"].notna().all() and agg.ci_lo.isna().all()


def test_one_seed_flagged():
    recs = [rp.RunRecord("p", "t", "state", "none", "s", {}, "sac", {}, 1, "finished", 1, 1, (0, 1), "", 1,
                         False, {"return_id": 5.0}, method="sac")]
    pt = rp.per_task_table(recs, ["return_id"])
    assert math.isnan(pt.ci.iloc[0]) and "one seed" in pt["flags"].iloc[0]


def _png_ok(path):
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.size > 0 and img.ndim == 3
    assert float(img[..., :3].std()) > 0, path


def test_report_of_tiny_sweep(tmp_path, capsys):
    f = tmp_path / "t.yaml"
    f.write_text("""
base: {obs: state, distraction: gaussian, noise_dim: 32}
grid:
  task: [cheetah/run, hopper/hop]
  noise_std: [1, 2]
  agent: [sac, sac-ln]
seeds: [1, 2]
include:
  - {obs: pixels, distraction: video, task: walker/walk, agent: sac, seeds: [1, 2]}
  - {obs: pixels, distraction: video, task: walker/walk, agent: rap, seeds: [1, 2]}
  - {obs: pixels, distraction: video, task: walker/walk, agent: rap, seeds: [3], fake_fail: true}
""")
    sweep = load_sweep(str(f))
    root = tmp_path / "runs"
    runs = sweep.runs(root, TINY)
    s = launch_sweep(runs, "t", root, "local", train_cmd=TRAIN_CMD, jobs=2, timeout=60, progress=False)
    assert s["failed"] == 1
    ut = tmp_path / "ut.csv"
    pd.DataFrame({"method": ["sac", "dbc", "sac", "simsr"], "obs": ["state", "state", "pixels", "pixels"],
                  "ms": [2.0, 4.0, 10.0, 17.5]}).to_csv(ut, index=False)
    out = tmp_path / "rep"
    assert rp.main_report([str(root), "--out", str(out), "--update-times", str(ut), "--reps", "200"]) == 0
    for name in ("report.md", "runs.csv", "per_task.csv", "aggregate.csv", "tables.tex", "ln_table.tex",
                 "ln_table.csv", "task_levels.csv", "update_time.csv", "gap_id_ood.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    pngs = sorted((out / "figures").glob("*.png"))
    kinds = {p.name.split("_")[0] for p in pngs}
    assert {"bars", "curves", "sensitivity", "gap", "ln"} <= kinds, kinds
    for p in pngs:
        _png_ok(p)
    runs_df = pd.read_csv(out / "runs.csv")
    assert len(runs_df) == len(runs)
    failed = runs_df[runs_df.status != "finished"]
    assert len(failed) == 1 and "unfinished" in failed["flags"].iloc[0]
    md = (out / "report.md").read_text()
    assert "unfinished" in md and "Runs needing attention" in md and "last 5% of budget" in md
    assert md.startswith("# metricrl report\n\n## Overview") and "Probability of improvement" in md
    assert "\n\n\n" not in md   # one blank line between blocks (there were runs of four after empty sections)
    for p in pngs:  # every figure is linked from report.md
        assert f"(figures/{p.name})" in md, p.name
    assert (out / "poi.csv").is_file() and kinds >= {"intervals", "poi"}
    assert "\\cellcolor" in (out / "ln_table.tex").read_text()
    u = pd.read_csv(out / "update_time.csv").set_index(["obs", "method"])
    assert u.loc[("state", "dbc"), "ratio"] == pytest.approx(2.0)
    assert u.loc[("pixels", "simsr"), "ratio"] == pytest.approx(1.75)
    assert u.loc[("pixels", "simsr"), "paper_ratio"] == pytest.approx(1.75)
    lv = pd.read_csv(out / "task_levels.csv").set_index("task")
    assert lv.loc["hopper/hop", "paper_avg"] == pytest.approx(64.7)
    # the fake trainer's known values: return_id at the last point = 10*seed + base + 100
    pt = pd.read_csv(out / "per_task.csv")
    row = pt[(pt.task == "walker/walk") & (pt.method == "rap") & (pt.metric == "return_ood")]
    assert len(row) == 1
    # --finished-only drops the failed run from the scores, still lists it
    out2 = tmp_path / "rep2"
    assert rp.main_report([str(root), "--out", str(out2), "--finished-only", "--no-figures",
                           "--metric", "return_id"]) == 0
    r2 = pd.read_csv(out2 / "runs.csv")
    assert len(r2) == len(runs) and (~r2.used).sum() == 1
    # missing runs of a sweep
    out3 = tmp_path / "rep3"
    assert rp.main_report([str(root), "--out", str(out3), "--no-figures", "--sweep", "ablation_dbc_normed",
                           "--root", str(root)]) == 0
    assert (pd.read_csv(out3 / "runs.csv").status == "missing").sum() == 6 * 4 * 12
    cap = capsys.readouterr()
    assert "report:" in cap.out
    # the long parts show progress bars on stderr (the bootstrap of a paper-sized sweep takes minutes) ...
    assert "reading runs" in cap.err and "bootstrap CIs (200 resamples)" in cap.err
    assert "probability of improvement" in cap.err and "writing figures" in cap.err
    assert re.search(r"\bfigures: +\d+%", cap.err)   # the figure step's own bar
    # ... and --quiet silences them for cluster logs
    assert rp.main_report([str(root), "--out", str(tmp_path / "rep4"), "--quiet", "--reps", "50",
                           "--metric", "return_id"]) == 0
    assert capsys.readouterr().err == ""


def test_report_bad_args(tmp_path, capsys):
    make_run(tmp_path / "r", evals=[(2_000_000, 1, 0)])
    assert rp.main_report([str(tmp_path), "--out", str(tmp_path / "o"), "--update-times",
                           str(tmp_path / "nope.csv")]) == 2
    # a mistyped run folder is an error, not an empty report
    assert rp.main_report([str(tmp_path / "runz"), "--out", str(tmp_path / "o2"), "--no-figures"]) == 2
    assert "no such folder" in capsys.readouterr().err and not (tmp_path / "o2").exists()
    assert rp.main_report([str(tmp_path), "--out", str(tmp_path / "o3"), "--window", "20", "10"]) == 2
    assert "LO <= HI" in capsys.readouterr().err
    # a folder without runs (a wrong root) is an error with the fix, and no empty report is written
    (tmp_path / "empty").mkdir()
    assert rp.main_report([str(tmp_path / "empty"), "--out", str(tmp_path / "o4")]) == 2
    assert "no run directories" in capsys.readouterr().err and not (tmp_path / "o4").exists()


def test_method_label_from_varying_agent_fields(tmp_path):
    for seed in (1, 2):
        for lam in (0.5, 0.3):
            make_run(tmp_path / f"dbc-{lam}-{seed}", agent="dbc", seed=seed, evals=[(2_000_000, 1, 0)],
                     task="walker/run")
    # a field that differs only between tasks (resolved per task) does not split the method
    for task, c in (("cheetah/run", 1.0), ("walker/walk", 2.0)):
        d = make_run(tmp_path / f"sac-{task.replace('/', '-')}", task=task, evals=[(2_000_000, 1, 0)])
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        cfg["agent"]["radius"] = c
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    recs = [rp.load_run(d)[0] for d in rp.find_run_dirs([tmp_path])]
    for r in recs:
        if r.agent == "dbc":
            r.agent_fields["lambda_M"] = 0.5 if "0.5" in r.path else 0.3
            r.agent_fields["description"] = f"DBC, edited for seed {r.seed}"   # prose: must not split a method
    ignored = rp.runs._label_methods(recs)
    assert {r.method for r in recs} == {"dbc[lambda_M=0.5]", "dbc[lambda_M=0.3]", "sac"}
    assert ignored["dbc"] == {"description": "a label, not behaviour"}


def test_ctrl_c_during_a_report_exits_130_with_a_message(tmp_path, monkeypatch, capsys):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(rp.cli, "build_report", interrupted)
    make_run(tmp_path / "r", evals=[(2_000_000, 1, 0)])
    assert rp.main_report([str(tmp_path), "--out", str(tmp_path / "o")]) == 130
    assert "interrupted" in capsys.readouterr().err


def test_a_run_folder_copied_elsewhere_is_not_counted_twice(tmp_path):
    for seed, v in ((1, 100), (2, 200), (3, 300)):
        make_run(tmp_path / "runs" / f"s{seed}", seed=seed, steps=1000, evals=[(1000, v, 0.5)])
    import shutil

    shutil.copytree(tmp_path / "runs" / "s1", tmp_path / "runs" / "zz_copy_of_s1")
    out = tmp_path / "rep"
    rep = rp.build_report([tmp_path / "runs"], out, metrics=["return_id"], reps=50, poi_reps=0, figures=False)
    pt = rep.per_task.iloc[0]
    assert pt.n_seeds == 3 and pt.seeds == "1,2,3" and pt["mean"] == pytest.approx(200.0)
    agg = rep.aggregate.iloc[0]
    assert agg.n_runs == 3 and agg["mean"] == pytest.approx(200.0)
    runs = pd.read_csv(out / "runs.csv").set_index("path")
    copy = runs.loc[str(tmp_path / "runs" / "zz_copy_of_s1")]
    assert not copy.used and "duplicate of" in copy["flags"] and str(tmp_path / "runs" / "s1") in copy["flags"]
    assert "1 duplicate(s)" in (out / "report.md").read_text()
    md = (out / "report.md").read_text()   # the attention table's paths are relative, inside the flags too
    assert "Paths relative to" in md and "duplicate of s1 (same setting" in md and str(tmp_path / "runs") + "/s1" \
        not in md.split("## Runs needing attention")[1].split("\n\nAll runs")[0]
    # a finished run wins over an unfinished one of the same seed, whatever the path order
    make_run(tmp_path / "runs" / "a_partial_s2", seed=2, steps=1000, evals=[(500, 999, 0.5)], status="running")
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep2", metrics=["return_id"], reps=50, poi_reps=0,
                          figures=False)
    assert rep.per_task.iloc[0]["mean"] == pytest.approx(200.0)
    # a short pilot of seed 3 next to the full run: the full run's budget wins, the pilot is flagged with both
    make_run(tmp_path / "runs" / "pilot_s3", seed=3, steps=200, evals=[(200, 5, 0.5)])
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep3", metrics=["return_id"], reps=50, poi_reps=0,
                          figures=False)
    assert rep.per_task.iloc[0]["mean"] == pytest.approx(200.0)
    pilot = pd.read_csv(tmp_path / "rep3" / "runs.csv").set_index("path").loc[str(tmp_path / "runs" / "pilot_s3")]
    assert not pilot.used and "budget 200 vs 1,000" in pilot["flags"]


def test_nan_and_inf_eval_values_are_flagged_and_left_out(tmp_path):
    make_run(tmp_path / "r" / "s1", seed=1, steps=1000, evals=[(900, 10, 0.5), (1000, float("nan"), float("inf"))])
    make_run(tmp_path / "r" / "s2", seed=2, steps=1000, evals=[(950, 30, 0.4), (1000, 50, float("inf"))])
    make_run(tmp_path / "r" / "s3", seed=3, steps=1000, evals=[(1000, 70, 0.6)])
    out = tmp_path / "rep"
    rep = rp.build_report([tmp_path / "r"], out, metrics=["return_id", "df_id"], reps=50, poi_reps=0,
                          figures=False)
    by_seed = {r.seed: r for r in rep.records}
    assert math.isnan(by_seed[1].scores["return_id"]) and math.isnan(by_seed[1].scores["df_id"])
    assert any("return_id: no finite value in the window" in f for f in by_seed[1].flags)
    assert by_seed[2].scores["df_id"] == pytest.approx(0.4)              # inf is not a value, not a score of inf
    assert any("df_id: 1 of 2 window points NaN/inf" in f for f in by_seed[2].flags)
    assert not by_seed[3].flags
    pt = rep.per_task.set_index("metric")
    assert pt.loc["return_id", "n_seeds"] == 2 and pt.loc["return_id", "seeds"] == "2,3"   # the seeds scored
    assert pt.loc["df_id", "seeds"] == "2,3" and pt.loc["df_id", "mean"] == pytest.approx(0.5)
    assert "no finite value in the window" in (out / "report.md").read_text()


def test_an_unfinished_run_without_a_score_does_not_flag_the_cell(tmp_path):
    """A run that failed before its first evaluation adds nothing to a cell; per_task.csv still said 'includes
    unfinished runs' where aggregate.csv (rightly) did not."""
    make_run(tmp_path / "r" / "s1", seed=1, steps=1000, evals=[(1000, 10.0, 0.5)])
    make_run(tmp_path / "r" / "s2", seed=2, steps=1000, evals=[], status="failed")
    rep = rp.build_report([tmp_path / "r"], tmp_path / "rep", metrics=["return_id"], reps=20, poi_reps=0,
                          figures=False)
    pt = rep.per_task.iloc[0]
    assert pt.n_seeds == 1 and "unfinished" not in pt["flags"], pt["flags"]
    make_run(tmp_path / "r" / "s3", seed=3, steps=1000, evals=[(500, 30.0, 0.5)], status="running")
    rep = rp.build_report([tmp_path / "r"], tmp_path / "rep2", metrics=["return_id"], reps=20, poi_reps=0,
                          figures=False)
    assert "includes unfinished runs" in rep.per_task.iloc[0]["flags"]   # a scored unfinished run still is


def test_a_repeated_eval_step_is_scored_once_and_flagged(tmp_path):
    # eval.csv files concatenated by hand: step 1000 twice; the window mean over 900 and 1000 must weigh each once
    make_run(tmp_path / "r" / "s1", seed=1, steps=1000, evals=[(900, 10, 0.5), (1000, 99, 0.1), (1000, 30, 0.3)])
    rec, ev = rp.load_run(tmp_path / "r" / "s1", window=(900, 1000))
    assert rec.scores["return_id"] == pytest.approx((10 + 30) / 2) and rec.n_points == 2
    assert ev["step"].tolist() == [900, 1000]
    assert any("repeats 1 step" in f for f in rec.flags)
    make_run(tmp_path / "r" / "s2", seed=2, steps=1000, evals=[(900, 10, 0.5), (1000, 30, 0.3)])
    assert not rp.load_run(tmp_path / "r" / "s2", window=(900, 1000))[0].flags


def test_curves_of_seeds_with_different_eval_steps_are_aligned():
    a = pd.DataFrame({"step": [100, 200, 300, 400], "return_id": [10.0, 20.0, 30.0, 40.0]})
    b = pd.DataFrame({"step": [150, 300, 450], "return_id": [15.0, 30.0, 45.0]})
    steps, vals = rp.figures._align_curves([a, b], "return_id")
    assert list(steps) == [100, 150, 200, 300, 400, 450]
    # both seeds lie on y = x / 10: the mean must too (it alternated between one seed and the other)
    mean = np.nanmean(vals, axis=0)
    np.testing.assert_allclose(mean, steps / 10)
    assert np.isnan(vals[1, 0]) and np.isnan(vals[0, -1])     # no extrapolation outside a run's own range
    assert (~np.isnan(vals)).sum(axis=0).tolist() == [1, 2, 2, 2, 2, 1]


def test_curve_legends_say_how_many_seeds_each_method_has(tmp_path, monkeypatch):
    """A figure of a half-done sweep must say so: simsr with 1 seed on one task and 3 on the other reads '1-3
    seeds', not like sac's 3 (before, no count was drawn at all)."""
    from matplotlib.figure import Figure

    run = lambda k: pd.DataFrame({"step": [100, 200], "return_id": [1.0 * k, 2.0 * k]})   # noqa: E731
    curves = {("state/gaussian", "cheetah/run", "sac"): [run(1), run(2), run(3)],
              ("state/gaussian", "walker/walk", "sac"): [run(1), run(2), run(3)],
              ("state/gaussian", "cheetah/run", "simsr"): [run(1)],
              ("state/gaussian", "walker/walk", "simsr"): [run(1), run(2), run(3)],
              ("state/gaussian", "walker/walk", "dbc"): [run(1)]}
    labels, real = [], Figure.legend

    def spy(self, handles, names, **k):
        labels.extend(names)
        return real(self, handles, names, **k)

    monkeypatch.setattr(Figure, "legend", spy)
    assert rp.fig_curves(curves, "state/gaussian", "return_id", tmp_path / "c.png")
    assert labels == ["sac (3 seeds)", "dbc (1 seed)", "simsr (1-3 seeds)"]
    _png_ok(tmp_path / "c.png")


def test_bar_figures_say_how_many_runs_a_bar_stands_for(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    def agg(n_runs):
        return pd.DataFrame([dict(setting=s, method=m, metric="return_id", mean=1.0, ci_lo=0.5, ci_hi=1.5, n_tasks=4,
                                  n_runs=n_runs(m)) for s in ("state/a", "state/b") for m in ("sac", "simsr")])

    titles, real = [], Figure.suptitle
    monkeypatch.setattr(Figure, "suptitle", lambda self, t, **k: titles.append(t) or real(self, t, **k))
    rp.fig_bars(agg(lambda m: 12), "return_id", "state", ["state/a", "state/b"], tmp_path / "a.png")
    assert titles[-1].endswith("(95% CI); 12 runs over 4 tasks per bar"), titles
    rp.fig_bars(agg(lambda m: 12 if m == "sac" else 7), "return_id", "state", ["state/a", "state/b"],
                tmp_path / "b.png")   # mid-sweep: each bar's own count
    assert titles[-1].endswith("; [n]: runs per bar"), titles
    ticks = []
    real_ticks = rp.figures._plt().Axes.set_xticks
    monkeypatch.setattr(rp.figures._plt().Axes, "set_xticks", lambda self, x, labels=None, **k: ticks.append(list(labels))
                        or real_ticks(self, x, labels, **k))
    rp.fig_bars(agg(lambda m: 12 if m == "sac" else 7), "return_id", "state", ["state/a"], tmp_path / "c.png")
    assert ticks == [["sac [12]", "simsr [7]"]]
    _png_ok(tmp_path / "b.png")
    iv = agg(lambda m: 12 if m == "sac" else 7).assign(iqm=1.0, iqm_lo=0.5, iqm_hi=1.5)
    real_y = rp.figures._plt().Axes.set_yticks
    yt = []
    monkeypatch.setattr(rp.figures._plt().Axes, "set_yticks", lambda self, y, labels=None, **k: yt.append(list(labels))
                        or real_y(self, y, labels, **k))
    rp.fig_intervals(iv, "return_id", "state", ["state/a"], tmp_path / "d.png")
    assert titles[-1].endswith("point estimate; [n]: runs per interval)") and yt[0] == ["sac [12]", "simsr [7]"]
    rp.fig_intervals(iv.assign(n_runs=12), "return_id", "state", ["state/a"], tmp_path / "e.png")
    assert titles[-1].endswith("; 12 runs over 4 tasks per interval)") and yt[-1] == ["sac", "simsr"]
    assert rp.figures._run_counts(iv.assign(n_runs=1, n_tasks=1), "bar") == (False, "; 1 run over 1 task per bar")


def test_bars_have_a_panel_only_for_settings_with_the_metric(tmp_path, monkeypatch):
    agg = pd.DataFrame([dict(setting=s, method=m, metric="return_ood", mean=100.0, ci_lo=90.0, ci_hi=110.0)
                        for s in ("pixels/video", "pixels/images") for m in ("sac", "simsr")])
    panels = []
    plt = rp.figures._plt()
    real = plt.subplots

    def spy(*a, **k):
        fig, axes = real(*a, **k)
        panels.append(axes.size)
        return fig, axes

    monkeypatch.setattr(plt, "subplots", spy)
    rp.fig_bars(agg, "return_ood", "pixels-backgrounds", ["pixels/images", "pixels/none", "pixels/noise",
                                                          "pixels/video"], tmp_path / "b.png")
    assert panels == [2]
    _png_ok(tmp_path / "b.png")


def test_a_method_has_the_same_colour_in_every_figure():
    a = rp.figures._colors(["sac", "sac-ln", "dbc", "simsr"])
    b = rp.figures._colors(["simsr", "sac", "dbc[lambda_M=0.3]", "dbc[lambda_M=0.5]"])
    assert a["sac"] == b["sac"] and a["simsr"] == b["simsr"]
    assert len({a["sac"], a["sac-ln"], a["dbc"], a["simsr"], b["dbc[lambda_M=0.3]"], b["dbc[lambda_M=0.5]"]}) == 6
    # a user's method keeps its colour whatever else is drawn beside it (before: the next free one, by position)
    assert rp.figures._colors(["sac", "my-method"])["my-method"] == rp.figures._colors(["my-method"])["my-method"] == \
        rp.figures._colors(["simsr", "dbc", "my-method"])["my-method"]
    # the isolated rows of Fig. 5.3compared: each phi_tilde objective in its metric's colour in every row
    rows = [rp.figures._colors(["sac-ln", "isolated-dbc", "isolated-mico", "isolated-simsr", "isolated-zp"]),
            rp.figures._colors(["sac-ln", "isolated-dbc-ln", "isolated-mico-ln", "isolated-simsr-ln", "isolated-zp-ln"]),
            rp.figures._colors(["sac-ln", "isolated-mico-zp-ln", "isolated-simsr-zp-ln"])]
    assert rows[0]["isolated-mico"] == rows[1]["isolated-mico-ln"] == rows[2]["isolated-mico-zp-ln"] == a_mico()
    assert rows[2]["isolated-simsr-zp-ln"] == a["simsr"] != rows[2]["isolated-mico-zp-ln"]
    assert len(set(rows[0].values())) == 5


def test_the_seven_methods_stay_apart_for_colour_blind_readers():
    """CIELAB distance between every two of the paper's 7 method colours, as seen with full deuteranopia and
    protanopia (Machado, Oliveira & Fernandes 2009, severity 1). tab20's pairs gave dbc / dbc-normed (green /
    red) a distance of 7.3 for a deuteranope and deepmdp / dbc 4.6 for a protanope: one colour to them."""
    import itertools

    from matplotlib.colors import to_rgb

    sim = {"deutan": np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413],
                               [-0.011820, 0.042940, 0.968881]]),
           "protan": np.array([[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216],
                               [-0.003882, -0.048116, 1.051998]]), "normal": np.eye(3)}

    def lab(c, m):   # sRGB -> linear -> simulated -> XYZ (D65) -> CIELAB
        c = np.asarray(to_rgb(c))
        c = np.clip(m @ np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4), 0, 1)
        xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]) @ c
        t = xyz / np.array([0.9505, 1.0, 1.089])
        f = np.where(t > (6 / 29) ** 3, np.cbrt(t), t / (3 * (6 / 29) ** 2) + 4 / 29)
        return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])

    colors = rp.figures._colors([*paper_numbers.METHODS, *(m + "-ln" for m in paper_numbers.METHODS)])
    for kind, m in sim.items():
        for a, b in itertools.combinations(paper_numbers.METHODS, 2):
            d = np.linalg.norm(lab(colors[a], m) - lab(colors[b], m))
            assert d > 15, (kind, a, b, round(float(d), 1))
    for base in paper_numbers.METHODS:   # the -ln variant: the same hue, lighter
        assert sum(colors[base + "-ln"][:3]) > sum(colors[base][:3])


def a_mico():
    return rp.figures._colors(["mico"])["mico"]


def test_runs_table_does_not_compare_records(tmp_path, monkeypatch):
    # `r in used` compared whole dataclass records: O(runs²), about a minute for the paper's 20,580 runs
    for seed in (1, 2):
        make_run(tmp_path / "r" / f"s{seed}", seed=seed, steps=1000, evals=[(1000, 10.0 * seed, 0.5)])

    def no_eq(self, other):
        raise AssertionError("RunRecord compared by value")

    monkeypatch.setattr(rp.RunRecord, "__eq__", no_eq)
    rp.build_report([tmp_path / "r"], tmp_path / "rep", metrics=["return_id"], reps=20, poi_reps=0, figures=False)
    assert pd.read_csv(tmp_path / "rep" / "runs.csv").used.all()


def test_one_folder_reached_twice_is_one_run(tmp_path, monkeypatch):
    for seed in (1, 2):
        make_run(tmp_path / "runs" / f"s{seed}", seed=seed, steps=1000, evals=[(1000, 10.0 * seed, 0.5)])
    monkeypatch.chdir(tmp_path)
    found = rp.find_run_dirs(["runs", tmp_path / "runs", "runs/s1"])
    assert len(found) == 2
    rep = rp.build_report(["runs", tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=20,
                          poi_reps=0, figures=False)
    assert len(rep.records) == 2 and not any(r.duplicate_of for r in rep.records)


def test_report_sweep_takes_the_overrides_the_sweep_was_launched_with(tmp_path, capsys):
    # a sweep launched with steps=1000 (and a filter) lives at other run folders than the plain sweep
    from metricrl.experiments.sweeps import resolve_runs

    root = tmp_path / "runs"
    args = ["ablation_dbc_normed", "steps=1000", "filter=task=walker/run", "seeds=1,2"]
    _, runs, _ = resolve_runs(args, root)
    assert len(runs) == 4 * 2 and all(r.overrides["steps"] == 1000 for r in runs)
    for r in runs[:-1]:  # all but one ran
        ov = r.overrides
        make_run(Path(r.run_dir), task=ov["task"], agent=ov["agent"], seed=ov["seed"], steps=1000,
                 evals=[(1000, 10.0 * ov["seed"], 0.5)])
    out = tmp_path / "rep"
    assert rp.main_report([str(root), "--out", str(out), "--no-figures", "--quiet", "--root", str(root),
                           "--sweep", *args]) == 0
    status = pd.read_csv(out / "runs.csv").status
    assert (status == "missing").sum() == 1 and (status == "finished").sum() == len(runs) - 1
    # without the overrides every run of the plain sweep (2.5M steps, 6 tasks x 4 methods x 12 seeds) is missing
    out2 = tmp_path / "rep2"
    assert rp.main_report([str(root), "--out", str(out2), "--no-figures", "--quiet", "--root", str(root),
                           "--sweep", "ablation_dbc_normed"]) == 0
    assert (pd.read_csv(out2 / "runs.csv").status == "missing").sum() == 6 * 4 * 12
    # a mistyped override is named before any run is read
    assert rp.main_report([str(root), "--out", str(out2), "--sweep", "ablation_dbc_normed", "filter=tsak=x"]) == 2
    assert "no run has the key 'tsak'" in capsys.readouterr().err


def test_a_missing_sweep_run_says_what_its_folder_has_instead(tmp_path):
    """A run whose trainer never started (a bad train_cmd) has a run dir with only run.log: 'no run dir' was
    false. A run dir outside the folders given is not absent either."""
    from metricrl.experiments.sweeps import resolve_runs

    root = tmp_path / "runs"
    args = ["ablation_dbc_normed", "steps=1000", "filter=task=walker/run", "seeds=1"]
    runs = resolve_runs(args, root)[1]
    never, elsewhere, done = runs[0].run_dir, runs[1].run_dir, runs[2].run_dir
    never.mkdir(parents=True)
    (never / "run.log").write_text("=== $ python -m metricrl trian\nmetricrl: unknown command 'trian'\n")
    for r in runs[1:3]:
        make_run(Path(r.run_dir), task="walker/run", agent=r.overrides["agent"], seed=1, steps=1000,
                 evals=[(1000, 10.0, 0.5)])
    out = tmp_path / "rep"
    assert rp.main_report([str(done), "--out", str(out), "--no-figures", "--quiet", "--root", str(root),
                           "--sweep", *args]) == 0
    df = pd.read_csv(out / "runs.csv").set_index("path")
    assert df.loc[str(never), "status"] == "missing"
    assert "trainer never started" in df.loc[str(never), "flags"] and "run.log" in df.loc[str(never), "flags"]
    assert "outside the folders read" in df.loc[str(elsewhere), "flags"]
    assert df.loc[str(runs[3].run_dir), "flags"] == "expected by the sweep, no run dir"
    assert df.loc[str(done), "status"] == "finished"


def _rec(task, method, seed, value, setting="s", window=(0, 1), obs="state", **scores):
    return rp.RunRecord("p", task, obs, "gaussian", setting, {"obs": obs, "distraction": "gaussian"}, method, {},
                        seed, "finished", 1, 1, window, "", 1, False, {"return_id": value, **scores}, method=method)


def test_score_matrix_uses_n_seeds_per_task_when_few_are_common():
    """Seeds {1,2,3} / {3,4}: one seed in common, but every task has two runs: the matrix keeps two per task
    (the common seed first), so the CI exists and the probability of improvement uses 4 runs, not 2."""
    mat, tasks, dropped = rp.score_matrix({"a": {1: 1.0, 2: 2.0, 3: 3.0}, "b": {3: 30.0, 4: 40.0}})
    assert dropped == 1 and mat.tolist() == [[3.0, 30.0], [1.0, 40.0]]
    recs = [_rec(t, a, sd, v + (0.5 if a == "simsr" and sd == 1 else 0.0))
            for a in ("sac", "simsr") for t, d in (("a", {1: 1.0, 2: 2.0, 3: 3.0}), ("b", {3: 30.0, 4: 40.0}))
            for sd, v in d.items()]
    agg = rp.aggregate_table(recs, ["return_id"], reps=200).set_index("method")
    assert np.isfinite(agg.loc["sac", "ci_lo"]) and "one seed" not in agg.loc["sac", "flags"]
    poi = rp.poi_table(recs, ["return_id"], reps=0)
    x = np.array([[3.0, 30.0], [1.5, 40.0]])      # simsr: seeds 3, 1 in task a; 3, 4 in task b
    y = np.array([[3.0, 30.0], [1.0, 40.0]])
    assert poi.n_runs.iloc[0] == 4 and poi.poi.iloc[0] == pytest.approx(oracle_poi(x, y))


def test_cells_mixing_reporting_windows_are_flagged():
    recs = [_rec("a", "sac", 1, 1.0, window=(1.95e6, 2.05e6)), _rec("a", "sac", 2, 2.0, window=(1.9e5, 2e5))]
    pt = rp.per_task_table(recs, ["return_id"])
    assert "mixed reporting windows: [190000, 200000], [1950000, 2050000]" in pt["flags"].iloc[0]
    agg = rp.aggregate_table(recs, ["return_id"], reps=0)
    assert "mixed reporting windows" in agg["flags"].iloc[0]
    same = rp.per_task_table([_rec("a", "sac", 1, 1.0), _rec("a", "sac", 2, 2.0)], ["return_id"])
    assert "mixed" not in same["flags"].iloc[0]


def test_setting_label_keys_on_the_noise_parameters_that_apply():
    px = {"obs": "pixels", "distraction": "noise"}
    assert rp.setting_of({**px, "pixel_noise_std": 0.5, "noise_std": 1.0})[0] == "pixels/noise std=0.5"
    assert rp.setting_of({**px, "pixel_noise_std": 1.0, "noise_std": 2.0})[0] == "pixels/noise"  # inert noise_std
    st = {"obs": "state", "distraction": "gaussian", "noise_std": 1.0, "noise_dim": 32}
    assert rp.setting_of(st)[0] == rp.setting_of({**st, "noise_mean": 0.0})[0] == "state/gaussian std=1 dim=32"
    label, params = rp.setting_of({**st, "noise_mean": 3})
    assert label == "state/gaussian std=1 dim=32 mean=3" and params["noise_mean"] == 3.0


def test_figure_groups_put_each_study_in_its_own_figure():
    ms = ["sac", "simsr", "my-method", "sac-ln", "dbc-ln", "dbc-normed", "dbc-normed-ln", "dbc-normed-huber-ln",
          "dbc-normed-target-ln", "simsr-basic", "simsr-withrp", "isolated-dbc", "isolated-zp", "isolated-dbc-ln",
          "isolated-zp-ln", "isolated-mico-zp-ln", "isolated-dbc-normed-zp-ln-nobaseln", "dbc[lambda_M=0.3]"]
    g = rp.figure_groups(ms)
    assert list(g) == ["", "ln", "dbc-normed-variants", "isolated", "isolated-ln", "isolated-zp-ln",
                       "isolated-zp-ln-nobaseln", "simsr-variants"]
    assert set(g[""]) == {"sac", "simsr", "dbc-normed", "my-method", "dbc[lambda_M=0.3]"}
    assert set(g["ln"]) == {"sac-ln", "dbc-ln", "dbc-normed-ln"}
    assert set(g["dbc-normed-variants"]) == {"dbc-normed-ln", "dbc-normed-huber-ln", "dbc-normed-target-ln"}
    assert set(g["simsr-variants"]) == {"simsr", "simsr-basic", "simsr-withrp"}
    assert set(g["isolated"]) == {"sac-ln", "isolated-dbc", "isolated-zp"}
    assert set(g["isolated-ln"]) == {"sac-ln", "isolated-dbc-ln", "isolated-zp-ln"}
    assert set(g["isolated-zp-ln"]) == {"sac-ln", "isolated-mico-zp-ln"}
    assert set(g["isolated-zp-ln-nobaseln"]) == {"sac", "isolated-dbc-normed-zp-ln-nobaseln"}
    assert rp.figure_groups(["sac", "simsr"]) == {"": ["sac", "simsr"]}


def test_levels_use_the_compared_methods_and_ln_pairs_skip_isolated():
    recs = [_rec(t, m, sd, v + sd) for t in ("cartpole/balance", "walker/run")
            for m, v in (("sac", 500.0), ("simsr", 900.0), ("isolated-dbc", 10.0), ("isolated-dbc-ln", 20.0),
                         ("sac-ln", 600.0), ("dbc-normed-huber-ln", 5.0))
            for sd in (1, 2)]
    pt = rp.per_task_table(recs, ["return_id"])
    lv = rp.task_levels_table(pt).set_index("task")
    assert (lv.n_methods == 2).all()
    assert lv.loc["walker/run", "min"] == pytest.approx(501.5) and lv.loc["walker/run", "max"] == pytest.approx(901.5)
    assert lv.loc["walker/run", "avg"] == pytest.approx(701.5)
    assert lv.loc["walker/run", "max_min"] == pytest.approx(901.5 / 501.5)
    assert lv.loc["walker/run", "paper_max_min"] == 6.6          # tab:state_levels: 776.1 / 117.4
    ln = rp.ln_table(pt)
    assert set(ln.method) == {"sac"} and ln["diff"].tolist() == pytest.approx([100.0, 100.0])


def test_fig51_rows_split_the_sigma_and_m_sweeps():
    params = {f"s{sd}-{m}": {"obs": "state", "distraction": "gaussian", "noise_std": sd, "noise_dim": m}
              for sd, m in ((0.2, 32), (1.0, 32), (8.0, 32), (1.0, 2), (1.0, 128), (4.0, 64))}
    rows = rp.groups._setting_rows(list(params), params)
    assert rows == [["s0.2-32", "s1.0-32", "s8.0-32"], ["s1.0-2", "s1.0-32", "s1.0-128"], ["s4.0-64"]]


def test_methods_filter_labels_gap_curves_and_ablation_figures(tmp_path):
    root = tmp_path / "runs"
    for agent, base in (("sac", 100), ("simsr", 300), ("isolated-dbc", 50), ("sac-ln", 150)):
        for seed in (1, 2):
            d = make_run(root / agent / f"s{seed}", agent=agent, seed=seed, steps=1000,
                         evals=[(500, base, 0.2), (1000, base + seed, 0.3)])
            ev = pd.read_csv(d / "eval.csv")
            ev["return_ood"] = ev["return_id"] - 40
            ev.to_csv(d / "eval.csv", index=False)
    out = tmp_path / "rep"
    rep = rp.build_report([root], out, reps=0, poi_reps=0)
    names = {p.name for p in rep.files}
    assert "bars_state-gaussian_return_id.png" in names and "bars_state-gaussian_isolated_return_id.png" in names
    assert "curves_state_gaussian_std_1_dim_32_gap_id_ood.png" in names
    tex = (out / "tables.tex").read_text()
    assert r"\label{tab:state_gaussian_std_1_dim_32_return_id}" in tex
    only = rp.build_report([root], tmp_path / "rep2", reps=0, poi_reps=0, figures=False, methods=["s*c", "simsr"])
    assert sorted({r.method for r in only.records}) == ["sac", "simsr"]
    assert "4 runs of other methods left out" in (tmp_path / "rep2" / "report.md").read_text()
    with pytest.raises(ValueError, match="matches no run's method.*isolated-dbc"):
        rp.build_report([root], tmp_path / "rep3", reps=0, figures=False, methods=["dbc"])
    assert rp.main_report([str(root), "--out", str(tmp_path / "rep4"), "--no-figures", "--methods", "nope"]) == 2


def test_id_df_on_a_fixed_image_is_flagged_as_trivial():
    recs = [rp.RunRecord("p", "cheetah/run", "pixels", dist, f"pixels/{dist}", {}, "sac", {}, sd, "finished", 1, 1,
                         (0, 1), "", 1, False, {"df_id": 1.0, "df_ood": 0.2}, method="sac")
            for dist in ("images", "video") for sd in (1, 2)]
    pt = rp.per_task_table(recs, ["df_id", "df_ood"]).set_index(["setting", "metric"])
    assert "by construction" in pt.loc[("pixels/images", "df_id"), "flags"]
    assert "by construction" not in pt.loc[("pixels/images", "df_ood"), "flags"]
    assert "by construction" not in pt.loc[("pixels/video", "df_id"), "flags"]
    agg = rp.aggregate_table(recs, ["df_id"], reps=0).set_index("setting")
    assert "by construction" in agg.loc["pixels/images", "flags"] and "by construction" not in agg.loc["pixels/video", "flags"]


def test_probability_of_improvement_uses_each_groups_own_baseline():
    """The 7 methods against sac; the -ln variants against sac-ln; the isolated phi~ objectives against the
    acting agent's own encoder (sac-ln, "phi~ by the Q loss"); the DBC-normed variants against dbc-normed-ln."""
    vals = {"sac": 1.0, "simsr": 3.0, "sac-ln": 2.0, "dbc-ln": 0.0, "isolated-dbc": 5.0, "dbc-normed-ln": 2.5,
            "dbc-normed-huber-ln": 1.5}
    recs = [_rec(t, m, sd, v + 0.01 * sd) for m, v in vals.items() for t in ("a", "b") for sd in (1, 2, 3)]
    poi = rp.poi_table(recs, ["return_id"], reps=0)
    got = {(g, m): (b, p) for g, m, b, p in zip(poi.group, poi.method, poi.baseline, poi.poi)}
    assert got[("", "simsr")] == ("sac", 1.0)
    assert got[("ln", "dbc-ln")] == ("sac-ln", 0.0)
    assert got[("isolated", "isolated-dbc")] == ("sac-ln", 1.0)
    assert got[("dbc-normed-variants", "dbc-normed-huber-ln")] == ("dbc-normed-ln", 0.0)
    assert ("isolated", "sac-ln") not in got and ("", "isolated-dbc") not in got


def test_runs_of_other_experiments_are_settings_of_their_own_not_duplicates(tmp_path):
    # the same task, method and seed trained on other clips (Kinetics next to DAVIS), or with another batch
    # size: two experiments, each scored in its own setting; before, one was dropped as a "duplicate"
    pix = dict(obs="pixels", distraction="video", steps=1000)
    make_run(tmp_path / "runs" / "kin", media_dir="/data/kinetics/train", media_eval_dir="/data/kinetics/eval",
             evals=[(1000, 100, 0.5)], **pix)
    make_run(tmp_path / "runs" / "davis", media_dir="/data/davis/train", media_eval_dir="/data/davis/eval",
             evals=[(1000, 300, 0.5)], **pix)
    make_run(tmp_path / "runs" / "b64", batch_size=64, steps=1000, evals=[(1000, 7, 0.5)])
    make_run(tmp_path / "runs" / "b128", steps=1000, evals=[(1000, 9, 0.5)])  # the default batch size, unwritten
    make_run(tmp_path / "runs" / "pilot", batch_size=128, steps=200, eval_every=100, evals=[(200, 1, 0.5)])
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=50, poi_reps=0,
                          figures=False)
    means = rep.per_task.set_index("setting")["mean"].to_dict()
    assert means == {"pixels/video media_dir=kinetics/train media_eval_dir=kinetics/eval": 100.0,
                     "pixels/video media_dir=davis/train media_eval_dir=davis/eval": 300.0,
                     "state/gaussian std=1 dim=32 batch_size=64": 7.0,
                     "state/gaussian std=1 dim=32 batch_size=128": 9.0}
    # a short pilot (another budget and eval cadence) of the same experiment is still a duplicate
    dup = {Path(r.path).name: r.duplicate_of for r in rep.records}
    assert dup == {"kin": "", "davis": "", "b64": "", "b128": "", "pilot": str(tmp_path / "runs" / "b128")}


def test_each_per_task_section_links_only_its_own_settings_curves(tmp_path):
    for dist in ("video", "video_gray"):
        for seed in (1, 2):
            make_run(tmp_path / "runs" / f"{dist}{seed}", obs="pixels", distraction=dist, seed=seed, steps=1000,
                     evals=[(500, 10 * seed, 0.5), (1000, 20 * seed, 0.6)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=50, poi_reps=0)
    md = (tmp_path / "rep" / "report.md").read_text()
    video = md.split("### return_id, pixels/video\n")[1].split("###")[0]
    gray = md.split("### return_id, pixels/video_gray\n")[1].split("###")[0]
    assert "curves_pixels_video_return_id.png" in video and "video_gray" not in video
    assert "curves_pixels_video_gray_return_id.png" in gray


def test_poi_of_one_run_against_one_is_flagged(tmp_path):
    make_run(tmp_path / "runs" / "a", agent="sac", steps=1000, evals=[(1000, 1, 0.5)])
    make_run(tmp_path / "runs" / "b", agent="simsr", steps=1000, evals=[(1000, 2, 0.5)])
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=50, poi_reps=20,
                          figures=False)
    poi = pd.read_csv(tmp_path / "rep" / "poi.csv")
    row = poi[poi.method == "simsr"].iloc[0]
    assert row.poi == 1.0 and "one run per task" in row["flags"]  # P = 1 from a single comparison: say so
    assert rep is not None


def test_bars_draw_error_bars_only_where_there_is_a_ci(tmp_path, monkeypatch):
    # a method with one seed has no CI: it drew a zero-length black cap, which reads as "no uncertainty"
    import matplotlib.axes

    drawn, texts = [], []
    real, real_text = matplotlib.axes.Axes.errorbar, matplotlib.axes.Axes.text
    monkeypatch.setattr(matplotlib.axes.Axes, "errorbar",
                        lambda self, x, y, *a, **k: drawn.append((list(x), list(y))) or real(self, x, y, *a, **k))
    monkeypatch.setattr(matplotlib.axes.Axes, "text",
                        lambda self, x, y, s, *a, **k: texts.append((x, s)) or real_text(self, x, y, s, *a, **k))
    for seed in (1, 2):
        make_run(tmp_path / "runs" / f"a{seed}", agent="sac", seed=seed, steps=1000, evals=[(1000, 10 * seed, 0.5)])
    make_run(tmp_path / "runs" / "b", agent="simsr", steps=1000, evals=[(1000, 2, 0.5)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=50, poi_reps=0)
    assert drawn and all(xs == [0] and ys == [pytest.approx(15.0)] for xs, ys in drawn)  # sac only, not simsr
    assert (1, "no CI") in texts and (0, "no CI") not in texts      # simsr's bar says why it has no whisker


def test_pixel_isolated_rows_use_sac_and_groups_without_their_own_methods_draw_nothing(tmp_path):
    """A tree with the state isolated sweep's acting agent (sac-ln) and the pixel isolated sweep (sac + phi~
    objectives): the pixel isolated figures and PoI compare against pixel sac (its encoder already ends in LN);
    no figure is drawn for a group in a setting where only its reference ran (before: five panels of sac-ln
    alone); the paper's LN table (state, IID Gaussian) is not put beside pixel pairs."""
    root = tmp_path / "runs"
    pix = dict(obs="pixels", distraction="video", steps=1000)
    for seed in (1, 2):
        for agent, ret in (("sac", 100), ("isolated-dbc", 100)):
            make_run(root / "px" / agent / f"s{seed}", agent=agent, seed=seed,
                     evals=[(500, ret, 0.1), (1000, ret + seed, 0.2 * seed)], **pix)
        make_run(root / "px" / "sac-ln" / f"s{seed}", agent="sac-ln", seed=seed,
                 evals=[(500, 90, 0.1), (1000, 90 + seed, 0.3)], **pix)
        make_run(root / "st" / "sac-ln" / f"s{seed}", agent="sac-ln", seed=seed, steps=1000,
                 distraction="random_projection", evals=[(500, 50, 0.1), (1000, 50 + seed, 0.3)])
        make_run(root / "st" / "sac" / f"s{seed}", agent="sac", seed=seed, steps=1000,
                 distraction="random_projection", evals=[(500, 40, 0.1), (1000, 40 + seed, 0.3)])
    out = tmp_path / "rep"
    rep = rp.build_report([root], out, reps=0, poi_reps=50)
    names = {p.name for p in rep.files}
    assert "bars_pixels-backgrounds_isolated_df_id.png" in names
    assert not any("random_projection_isolated" in n or "random-projection_isolated" in n for n in names), names
    poi = pd.read_csv(out / "poi.csv")
    iso = poi[(poi.group == "isolated") & (poi.method == "isolated-dbc")]
    assert set(iso.baseline) == {"sac-ln"}          # sac-ln ran on pixels here: the named base agent wins
    ln = pd.read_csv(out / "ln_table.csv")
    assert set(ln.setting) == {"pixels/video", "state/random_projection std=1 dim=32"}
    assert ln.paper_R.isna().all() and ln.paper_R_ln.isna().all()   # neither is the paper's state Gaussian table
    # without pixel sac-ln (the isolated_pixels sweep runs sac): pixel sac is the isolated rows' baseline
    import shutil
    shutil.rmtree(root / "px" / "sac-ln")
    rep = rp.build_report([root], tmp_path / "rep2", reps=0, poi_reps=50)
    poi = pd.read_csv(tmp_path / "rep2" / "poi.csv")
    iso = poi[(poi.group == "isolated") & (poi.method == "isolated-dbc")]
    assert set(iso.baseline) == {"sac"} and len(iso)
    curves = [p.name for p in rep.files if p.name.startswith("curves_pixels_video_isolated")]
    assert curves, [p.name for p in rep.files]


def test_ln_table_has_the_papers_numbers_only_beside_state_gaussian_pairs():
    recs = [_rec("cartpole/balance", m, sd, v + sd) for m, v in (("sac", 900.0), ("sac-ln", 950.0)) for sd in (1, 2)]
    ln = rp.ln_table(rp.per_task_table(recs, ["return_id"]))
    assert ln.paper_R.tolist() == [967.5]           # tab:5.2ln, SAC on cartpole/balance


def test_background_runs_on_the_bundled_offline_media_are_flagged(tmp_path, capsys):
    from metricrl.experiments.sweeps import main_sweep

    pix = dict(obs="pixels", distraction="video", steps=1000, evals=[(1000, 100, 0.5)])
    for seed in (1, 2):
        make_run(tmp_path / "runs" / "off" / f"s{seed}", seed=seed, **pix)
        make_run(tmp_path / "runs" / "kin" / f"s{seed}", seed=seed, media_dir="/data/kin/train",
                 media_eval_dir="/data/kin/eval", **pix)
        make_run(tmp_path / "runs" / "clean" / f"s{seed}", seed=seed, obs="pixels", distraction="none",
                 steps=1000, evals=[(1000, 100, 0.5)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=0, poi_reps=0, figures=False)
    pt = pd.read_csv(tmp_path / "rep" / "per_task.csv")
    flagged = pt[pt["flags"].fillna("").str.contains("offline media")]
    assert set(flagged.setting) == {"pixels/video media_dir=None media_eval_dir=None"}   # not kin/train, not none
    assert "**2 runs with image / video backgrounds used the bundled offline media**" in (
        tmp_path / "rep" / "report.md").read_text()
    # the sweep says so before launching
    assert main_sweep(["pixel_id", f"root={tmp_path / 'sw'}", "dry_run=true", "filter=task=cheetah/run,seed=1"]) == 0
    err = capsys.readouterr().err
    assert "28 of 42 runs have image / video backgrounds without media_dir= and media_eval_dir=" in err
    from PIL import Image

    for sub in ("train", "eval"):  # images for the images settings, a clip (a sequence folder) for the video ones
        (tmp_path / "media" / sub / "clip").mkdir(parents=True)
        for i in range(3):
            Image.new("RGB", (96, 96), (40 * i, 90, 200)).save(tmp_path / "media" / sub / f"{i}.png")
            Image.new("RGB", (96, 96), (90, 40 * i, 200)).save(tmp_path / "media" / sub / "clip" / f"{i}.png")
    assert main_sweep(["pixel_id", f"root={tmp_path / 'sw'}", "dry_run=true", "filter=task=cheetah/run,seed=1",
                       f"media_dir={tmp_path / 'media' / 'train'}",
                       f"media_eval_dir={tmp_path / 'media' / 'eval'}"]) == 0, capsys.readouterr().err
    assert "offline" not in capsys.readouterr().err


def test_foreign_config_files_do_not_hide_or_fake_runs(tmp_path):
    """A Hydra output or a sweep file named config.yaml above or beside the runs: before, the search stopped there
    (every run below was skipped) or scored it as a method "?" in a setting "state/none"."""
    root = tmp_path / "runs"
    for seed in (1, 2):
        make_run(root / "sweep" / "sac" / f"s{seed}", seed=seed, steps=1000, evals=[(1000, 100 + seed, 0.5)])
    (root / "sweep" / "config.yaml").write_text("sweep: x\n")
    (root / "hydra_out").mkdir()
    (root / "hydra_out" / "config.yaml").write_text("defaults: []\nlr: 0.1\n")
    rep = rp.build_report([root], tmp_path / "rep", reps=0, poi_reps=0, figures=False)
    assert sorted((r.method, r.seed) for r in rep.records) == [("sac", 1), ("sac", 2)]
    md = (tmp_path / "rep" / "report.md").read_text()
    assert md.count("not a metricrl run") == 2


def test_aggregates_flag_unfinished_and_last_point_runs_and_cis_repeat(tmp_path):
    root = tmp_path / "runs"
    for seed in (1, 2, 3):
        for task in ("cartpole/balance", "walker/walk"):
            make_run(root / task.replace("/", "-") / f"s{seed}", task=task, seed=seed, steps=1000,
                     evals=[(500, 10 * seed, 0.1), (1000, 100 + 7 * seed, 0.2)])
    make_run(root / "going", task="cheetah/run", seed=1, steps=1000, status="running", evals=[(500, 50, 0.1)])
    make_run(root / "going2", task="cheetah/run", seed=2, steps=1000, evals=[(1000, 60, 0.1)])
    a = rp.build_report([root], tmp_path / "rep", reps=300, poi_reps=0, figures=False)
    agg = pd.read_csv(tmp_path / "rep" / "aggregate.csv")
    flags = agg[agg.metric == "return_id"]["flags"].iloc[0]
    assert "includes unfinished runs" in flags and "some runs: last point, not window" in flags
    b = rp.build_report([root], tmp_path / "rep2", reps=300, poi_reps=0, figures=False)
    assert a is not b
    assert pd.read_csv(tmp_path / "rep2" / "aggregate.csv").equals(agg)   # rliable's global np.random: seeded


def test_setting_order_latex_digits_and_one_line_cells():
    params = {f"std={sd} dim={m}": {"obs": "state", "distraction": "gaussian", "noise_std": sd, "noise_dim": m}
              for sd, m in ((1.0, 128), (1.0, 16), (8.0, 32), (1.0, 2), (0.2, 32), (1.0, 32))}
    params.update({d: {"obs": "pixels", "distraction": d} for d in ("video", "images", "none", "noise",
                                                                     "images_gray", "video_gray")})
    order = sorted(params, key=lambda s: rp.setting_key(s, params[s]))
    assert order == ["std=0.2 dim=32", "std=1.0 dim=32", "std=8.0 dim=32", "std=1.0 dim=2", "std=1.0 dim=16",
                     "std=1.0 dim=128", "none", "images_gray", "images", "video_gray", "video", "noise"]
    recs = [_rec("cartpole/balance", "sac", sd, 0.1234 + 0.01 * sd, df_id=0.4321 + 0.01 * sd) for sd in (1, 2)]
    pt = rp.per_task_table(recs, ["df_id"])
    assert "0.447" in rp.latex_per_task(pt, "s", "df_id")             # mean of 0.4421, 0.4521 to 3 digits (was 0.4)
    md = rp.markdown_table(pd.DataFrame([{"run": "a", "flags": "unreadable: while parsing\n  in line 3\n"}]))
    assert md.count("\n") == 3                                        # header, rule, one row


def test_an_isolated_sweep_alone_draws_no_ln_figure_of_sac_ln_alone(tmp_path):
    root = tmp_path / "runs"
    for seed in (1, 2):
        for agent, ret in (("sac-ln", 100), ("isolated-dbc", 100), ("isolated-mico", 90)):
            make_run(root / agent / f"s{seed}", agent=agent, seed=seed, steps=1000,
                     evals=[(500, ret, 0.1), (1000, ret + seed, 0.2 * seed)])
    rep = rp.build_report([root], tmp_path / "rep", reps=0, poi_reps=0)
    names = {p.name for p in rep.files}
    assert "bars_state-gaussian_isolated_df_id.png" in names
    assert not any("_ln_" in n for n in names), sorted(names)


def test_ln_table_lists_methods_in_the_papers_order():
    recs = [_rec("cartpole/balance", m, sd, 1.0 + sd) for m in ("simsr", "simsr-ln", "dbc", "dbc-ln", "sac",
                                                                  "sac-ln", "mico", "mico-ln") for sd in (1, 2)]
    ln = rp.ln_table(rp.per_task_table(recs, ["return_id"]))
    assert ln.method.tolist() == ["sac", "dbc", "mico", "simsr"]      # tab:5.2ln's columns (was alphabetical)


def test_a_damaged_summary_is_not_reported_as_missing(tmp_path):
    d = make_run(tmp_path / "runs" / "a", steps=1000, evals=[(1000, 5, 0.5)])
    (d / "summary.json").write_text('{"status": "fin')                  # a copy cut short
    make_run(tmp_path / "runs" / "b", seed=2, steps=1000, evals=[(1000, 6, 0.5)], status=None)
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=0, poi_reps=0, figures=False)
    assert {r.seed: r.status for r in rep.records} == {1: "summary.json unreadable", 2: "no summary"}


def test_relative_run_folders_with_absolute_missing_runs_keep_their_common_root(tmp_path, monkeypatch):
    # `report sw --root /abs/sw --sweep ...`: run folders as typed (relative), the sweep's expected runs absolute
    monkeypatch.chdir(tmp_path)
    for seed in (1, 2):
        make_run(Path("sw") / f"sac-{seed}", seed=seed, evals=[(2_000_000, 1, 0)], status="running")
    gone = tmp_path / "sw" / "sac-3"
    rp.build_report(["sw"], tmp_path / "rep", expected=[str(gone)], figures=False, reps=10, poi_reps=0)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "**Runs found**: 2 under `sw`:" in md
    assert "Paths relative to `sw`." in md
    attention = md.split("## Runs needing attention", 1)[1].split("All runs with status", 1)[0]
    rows = [line.split("|")[1].strip() for line in attention.splitlines() if line.startswith("| sac-")]
    assert rows == ["sac-1", "sac-2", "sac-3"] and str(tmp_path) not in attention
    assert rp.document._common_root(["/abs/x/run1", "/abs/y/run2"]) == "/abs"  # outside the working directory: absolute


def test_a_baseline_that_names_no_method_is_an_error_listing_the_methods(tmp_path, capsys):
    for agent in ("sac", "simsr", "dbc"):
        for seed in (1, 2):
            make_run(tmp_path / "runs" / agent / f"s{seed}", agent=agent, seed=seed, evals=[(2_000_000, seed, 0.1)])
    for agent in ("sac", "dbc"):  # a setting without simsr
        make_run(tmp_path / "runs" / "px" / agent, agent=agent, obs="pixels", distraction="none",
                 evals=[(2_000_000, 9, 0.1)])
    out = tmp_path / "rep"
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--quiet",
                           "--baseline", "sacc"]) == 2
    err = capsys.readouterr().err
    assert "--baseline sacc is not a method of this report; the methods found: sac, dbc, simsr" in err
    assert not (out / "report.md").exists()  # before the bootstrap and the files
    # filtered out by --methods: not a method of this report either
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--quiet",
                           "--baseline", "simsr", "--methods", "sac", "dbc"]) == 2
    assert "the methods found: sac, dbc" in capsys.readouterr().err
    # a baseline missing from one setting only still works: that setting falls back to its first method
    pytest.importorskip("rliable")
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--quiet",
                           "--baseline", "simsr", "--poi-reps", "0", "--metric", "return_id"]) == 0
    poi = pd.read_csv(out / "poi.csv")
    assert sorted(poi[["setting", "method", "baseline"]].values.tolist()) == [
        ["pixels/none", "dbc", "sac"], ["state/gaussian std=1 dim=32", "dbc", "simsr"],
        ["state/gaussian std=1 dim=32", "sac", "simsr"]]


def test_baseline_of_a_report_of_ln_variants_only(tmp_path):
    # the -ln group compares against the baseline's -ln: --baseline simsr (or simsr-ln) must pick simsr-ln there
    pytest.importorskip("rliable")
    for agent in ("sac-ln", "simsr-ln", "dbc-ln"):
        for seed in (1, 2):
            make_run(tmp_path / "runs" / agent / f"s{seed}", agent=agent, seed=seed, evals=[(2_000_000, seed, 0.1)])
    for b in ("simsr", "simsr-ln"):
        out = tmp_path / f"rep-{b}"
        assert rp.main_report([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--quiet",
                               "--baseline", b, "--poi-reps", "0", "--metric", "return_id"]) == 0, b
        assert set(pd.read_csv(out / "poi.csv").baseline) == {"simsr-ln"}, b
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(tmp_path / "x"), "--no-figures", "--quiet",
                           "--baseline", "mico"]) == 2                           # still a typo / absent method


def test_eval_rows_without_a_step_are_not_repeats(tmp_path):
    d = make_run(tmp_path / "r" / "s1", seed=1, steps=1000, evals=[(900, 10, 0.5), (1000, 30, 0.3)])
    with open(d / "eval.csv", "a") as f:  # two damaged rows: no step
        f.write("," * (len(open(d / "eval.csv").readline().split(",")) - 1) + "\n")
        f.write("," * (len(open(d / "eval.csv").readline().split(",")) - 1) + "\n")
    rec, _ = rp.load_run(d, window=(900, 1000))
    assert not any("repeats" in f for f in rec.flags) and rec.scores["return_id"] == pytest.approx(20)


def test_agent_fields_without_effect_do_not_split_a_method(tmp_path):
    def run(name, agent, seed, lam, value):
        d = make_run(tmp_path / "runs" / name, agent=agent, seed=seed, evals=[(2_000_000, value, 0.1)])
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        cfg["agent"]["lambda_M"] = lam
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))

    run("sac-1", "sac", 1, 0.3, 10)
    run("sac-2", "sac", 2, 0.5, 20)
    run("sac-2-again", "sac", 2, 0.3, 25)   # seed 2 again, only lambda_M (inert on SAC) differs: a duplicate
    for seed in (1, 2):                     # on DBC lambda_M weighs its metric loss: it still splits the method
        run(f"dbc-a{seed}", "dbc", seed, 0.3, 30)
        run(f"dbc-b{seed}", "dbc", seed, 0.5, 40)
    out = tmp_path / "rep"
    rep = rp.build_report([tmp_path / "runs"], out, figures=False, reps=10, poi_reps=0, metrics=["return_id"])
    assert {r.method for r in rep.records} == {"sac", "dbc[lambda_M=0.3]", "dbc[lambda_M=0.5]"}
    dup = [r for r in rep.records if r.duplicate_of]
    assert [Path(r.path).name for r in dup] == ["sac-2-again"] and Path(dup[0].duplicate_of).name == "sac-2"
    assert "agent fields with no effect for this method differ: lambda_M=0.3 vs 0.5" in dup[0].flags[-1]
    per_task = pd.read_csv(out / "per_task.csv")
    sac = per_task[(per_task.method == "sac") & (per_task.metric == "return_id")]
    assert sac["mean"].tolist() == [pytest.approx(15.0)]   # seeds 1 and 2, each once
    md = (out / "report.md").read_text()
    assert ("**Agent fields with no effect** differ between runs of one preset and do not split its method "
            "(the trainer warned about them): `sac`: lambda_M (it has no metric loss (metric_loss=null)).") in md
    if rp.rliable_modules() is not None:
        poi = pd.read_csv(out / "poi.csv")
        assert set(poi.baseline) == {"sac"}
    assert "lambda_M" in rp.inert_agent_fields("sac", {"lambda_M": 0.3})
    assert "lambda_M" not in rp.inert_agent_fields("dbc", {"lambda_M": 0.3})
    assert rp.inert_agent_fields("no-such-preset", {"lambda_M": 0.3}) == {}


def test_a_metric_no_run_logs_is_said_not_left_as_empty_sections(tmp_path, capsys):
    _synthetic(tmp_path)
    out = tmp_path / "rep"
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(out), "--no-figures", "--quiet",
                           "--metric", "df_ood"]) == 0
    note = "df_ood: no run logs it (state runs have no OOD evaluation)"
    assert f"metricrl report: not reported: {note}" in capsys.readouterr().err
    md = (out / "report.md").read_text()
    assert f"- **Metrics not reported**: {note}." in md
    aggs = md.split("## Aggregates over tasks\n", 1)[1].split("##", 1)[0]
    per_task = md.split("## Per task (mean ± 95% CI over seeds)\n", 1)[1]
    assert aggs.strip() == f"Nothing to aggregate: {note}." and per_task.strip() == f"Nothing to show: {note}."
    # pixels without a held-out background: another reason; a metric logged but never finite: that instead
    make_run(tmp_path / "px", obs="pixels", distraction="none", evals=[(2_000_000, 5, "nan")])
    make_run(tmp_path / "px2", seed=2, obs="pixels", distraction="none",
             evals=[(1_000_000, 5, 0.1), (2_000_000, 5, "nan")])
    rep = rp.build_report([tmp_path / "px", tmp_path / "px2"], out, figures=False, reps=10, poi_reps=0,
                          metrics=["return_ood", "df_id"])
    assert rep.not_reported == [
        "return_ood: no run logs it (only pixel runs with image / video backgrounds have an OOD evaluation, on "
        "held-out media)",
        "df_id: no run has a finite value of it in its reporting window (see runs.csv's flags)"]
    # the default metrics: report.md still says which are absent, stderr stays quiet while some are reported
    rep = rp.build_report([tmp_path / "runs"], out, figures=False, reps=10, poi_reps=0)
    assert rep.not_reported == [] and "- **Metrics not reported**: return_ood: no run logs it (state runs" in (
        out / "report.md").read_text()


def test_long_setting_labels_do_not_collide_in_panel_titles(tmp_path, monkeypatch):
    settings = [f"state/gaussian std={s} dim=32 init_updates=100 num_envs=2" for s in (0.2, 1, 4, 8)]
    agg = pd.DataFrame([dict(setting=s, method=m, metric="return_id", mean=100.0 + 10 * i, ci_lo=90.0, ci_hi=130.0,
                             iqm=100.0, iqm_lo=90.0, iqm_hi=120.0)
                        for s in settings for i, m in enumerate(("sac", "simsr"))])
    poi = pd.DataFrame([dict(setting=s, metric="return_id", group="", method="simsr", baseline="sac", poi=0.6,
                             poi_lo=0.4, poi_hi=0.8) for s in settings])
    plt = rp.figures._plt()
    figs, close = [], plt.close
    monkeypatch.setattr(plt, "close", figs.append)  # keep the figures to measure them
    rp.fig_bars(agg, "return_id", "state-gaussian", settings, tmp_path / "bars.png")
    rp.fig_intervals(agg, "return_id", "state-gaussian", settings, tmp_path / "intervals.png")
    rp.fig_poi(poi, "return_id", "state-gaussian", settings, tmp_path / "poi.png")
    assert len(figs) == 3
    for fig in figs:
        renderer = fig.canvas.get_renderer()
        boxes = [ax.title.get_window_extent(renderer) for ax in fig.axes if ax.get_title()]
        assert len(boxes) >= 4
        for i, a in enumerate(boxes):
            for b in boxes[i + 1:]:
                assert not a.overlaps(b), (a, b)
        for ax in fig.axes:  # the whole label is still there, only wrapped
            if ax.get_title():
                assert ax.get_title().replace("\n", "").replace(" ", "").endswith("init_updates=100num_envs=2")
        close(fig)
    for name in ("bars", "intervals", "poi"):
        _png_ok(tmp_path / f"{name}.png")


def test_a_narrow_panel_title_shrinks_its_font_rather_than_cut_a_word():
    plt = rp.figures._plt()
    fig = plt.figure(figsize=(8, 2))
    narrow = fig.add_axes([0.1, 0.1, 0.08, 0.7])  # 0.64 in: 9 characters at 8 pt
    wide = fig.add_axes([0.3, 0.1, 0.6, 0.7])
    text = "gaussian std=1 dim=32 init_updates=100 num_envs=2"
    rp.figures._set_title(narrow, text)
    rp.figures._set_title(wide, text)
    for ax in (narrow, wide):  # every line holds whole words of the label, in order
        assert ax.get_title().replace("\n", " ").split() == text.split()
    assert narrow.title.get_fontsize() < 8 and wide.title.get_fontsize() == 8
    renderer = fig.canvas.get_renderer()
    box, panel = narrow.title.get_window_extent(renderer), narrow.get_window_extent(renderer)
    assert box.width <= panel.width * 1.6  # ~ the panel's width, not a one-line label running over its neighbours
    plt.close(fig)


def test_runs_linked_into_a_selection_folder_are_found_once_and_a_link_loop_ends(tmp_path):
    a = make_run(tmp_path / "sweep" / "a", seed=1, evals=[(100, 5, 0)])
    b = make_run(tmp_path / "sweep" / "b", seed=2, evals=[(100, 6, 0)])
    sel = tmp_path / "selection"
    sel.mkdir()
    (sel / "first").symlink_to(a, target_is_directory=True)
    (sel / "second").symlink_to(b, target_is_directory=True)
    (sel / "again").symlink_to(a, target_is_directory=True)   # the same run twice: one run
    (sel / "loop").symlink_to(sel, target_is_directory=True)  # a link back up: the walk must end
    found = rp.find_run_dirs([sel])
    assert sorted(p.resolve() for p in found) == sorted([a.resolve(), b.resolve()])


def test_a_groups_reference_method_is_compared_on_the_groups_own_tasks_only(tmp_path, monkeypatch):
    # simsr ran on 5 tasks (the main sweep), its variant on 3 (the ablation sweep): the simsr-variants figures
    # must compare them on those 3, while aggregate.csv keeps simsr over all 5
    tasks = ["cartpole/balance", "finger/turn_easy", "walker/run", "quadruped/run", "hopper/hop"]
    for i, t in enumerate(tasks):
        for seed in (1, 2):
            make_run(tmp_path / "runs" / f"simsr_{i}_{seed}", task=t, agent="simsr", seed=seed,
                     evals=[(2_000_000, 100.0 * i + seed, 0.1 * i)])
            if i < 3:
                make_run(tmp_path / "runs" / f"basic_{i}_{seed}", task=t, agent="simsr-basic", seed=seed,
                         evals=[(2_000_000, 50.0 + i, 0.5)])
    # pixels, held-out media: sac on 2 tasks, an isolated agent (sac is its acting agent there) on 1
    for t, gap in (("cartpole/balance", 30.0), ("finger/spin", 90.0)):
        for seed in (1, 2):
            kw = dict(task=t, seed=seed, obs="pixels", distraction="video")
            make_run(tmp_path / "runs" / f"psac_{t[:4]}_{seed}", agent="sac", evals=[(2_000_000, 500.0, 0.2, 500 - gap)],
                     **kw)
            if t == "cartpole/balance":
                make_run(tmp_path / "runs" / f"piso_{seed}", agent="isolated-simsr", evals=[(2_000_000, 500.0, 0.3, 480)],
                         **kw)
    bars, curves = [], []
    for mod in (rp.build, rp.figures):   # build draws the bars, figures.fig_gap too
        monkeypatch.setattr(mod, "fig_bars", lambda agg, metric, title, settings, path, **kw: bars.append((path.name, agg)))
    real_curves = rp.fig_curves
    monkeypatch.setattr(rp.build, "fig_curves", lambda sub, s, m, path, group="": curves.append((path.name, set(sub)))
                        or real_curves(sub, s, m, path, group))
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=200, poi_reps=50)

    agg = pd.read_csv(tmp_path / "rep" / "aggregate.csv")
    row = agg[(agg.method == "simsr") & (agg.metric == "return_id")].iloc[0]
    assert row.n_tasks == 5 and row["mean"] == pytest.approx(np.mean([100 * i + 1.5 for i in range(5)]))
    shown = dict(bars)["bars_state-gaussian_simsr-variants_return_id.png"]
    s_row = shown[(shown.method == "simsr") & (shown.metric == "return_id")].iloc[0]
    assert s_row.n_tasks == 3 and s_row["mean"] == pytest.approx(np.mean([100 * i + 1.5 for i in range(3)]))
    assert "tasks of the simsr-variants group's own methods only (3)" in s_row["flags"]
    main = dict(bars)["bars_state-gaussian_return_id.png"]   # the 7 methods' figure: simsr over all 5
    assert main[(main.method == "simsr") & (main.metric == "return_id")].iloc[0].n_tasks == 5
    panels = dict(curves)["curves_state_gaussian_std_1_dim_32_simsr-variants_return_id.png"]
    assert {k[1] for k in panels if k[2] == "simsr"} == set(tasks[:3])
    # the ID - OOD gap: one figure per group, the isolated one with sac on the isolated agent's task only
    gap_main, gap_iso = dict(bars)["gap_id_ood.png"], dict(bars)["gap_id_ood_isolated.png"]
    assert set(gap_main.method) == {"sac"} and gap_main.iloc[0]["mean"] == pytest.approx(60.0)
    assert set(gap_iso.method) == {"sac", "isolated-simsr"}
    assert gap_iso[gap_iso.method == "sac"].iloc[0]["mean"] == pytest.approx(30.0)
    assert gap_iso[gap_iso.method == "isolated-simsr"].iloc[0]["mean"] == pytest.approx(20.0)
    # per-task tables in the paper's task order (easy to hard), not by name
    pt = pd.read_csv(tmp_path / "rep" / "per_task.csv")
    st = pt[(pt.method == "simsr") & (pt.metric == "return_id") & (pt.obs == "state")]
    assert list(st.task) == tasks
    # report.md: one table per method group (a folder of every sweep has 40 methods), rows in the paper's order
    md = (tmp_path / "rep" / "report.md").read_text()
    block = md.split("### return_id, state/gaussian std=1 dim=32\n", 1)[1].split("###", 1)[0]
    main, variants = ([ln for ln in part.splitlines() if ln.startswith("|")]
                      for part in block.split("Group `simsr-variants`:", 1))
    assert main[0] == "| task | simsr |" and [ln.split("|")[1].strip() for ln in main[2:]] == tasks
    assert variants[0] == "| task | simsr | simsr-basic |"
    assert [ln.split("|")[1].strip() for ln in variants[2:]] == tasks[:3]
    agg_md = md.split("### return_id\n", 1)[1].split("###", 1)[0]
    variants_agg = agg_md.split("Mean over tasks [95% CI], group `simsr-variants`:", 1)[1].split(":\n", 1)[0]
    row = next(ln for ln in variants_agg.splitlines() if ln.startswith("| state/gaussian"))
    assert row.split("|")[2].strip().startswith(f"{np.mean([100 * i + 1.5 for i in range(3)]):.1f} [")  # as the bars'
    main_agg = agg_md.split("Mean over tasks [95% CI]:", 1)[1].split(":\n", 1)[0]
    row = next(ln for ln in main_agg.splitlines() if ln.startswith("| state/gaussian"))
    assert f"{np.mean([100 * i + 1.5 for i in range(5)]):.1f} [" in row   # the 7 methods' table: all 5 tasks
    assert "Mean over tasks [95% CI], group `isolated`:" in agg_md
    assert "; probability of improvement over the baseline with rliable." in md
    # the reference narrowed to the group's own tasks says so in report.md too (it was in the figure's data only)
    assert ("simsr on `state/gaussian std=1 dim=32`, group `simsr-variants`: tasks of the simsr-variants group's "
            "own methods only (3)") in agg_md
    # the gap table is one per group, as its figures: sac beside the isolated agent on that agent's task only
    gap_md = md.split("## ID - OOD reward gap", 1)[1].split("\n## ", 1)[0]
    main_gap, iso_gap = ([ln.split("|")[1:5] for ln in part.splitlines() if ln.startswith("| pixels")]
                         for part in gap_md.split("Group `isolated`:", 1))
    assert [[c.strip() for c in r] for r in main_gap] == [["pixels/video", "sac", "2", "60.0"]]
    assert [[c.strip() for c in r] for r in iso_gap] == [["pixels/video", "sac", "1", "30.0"],
                                                         ["pixels/video", "isolated-simsr", "1", "20.0"]]
    # per task on pixels: the isolated rows' table has their acting agent, plain sac, beside them
    block = md.split("### return_id, pixels/video\n", 1)[1].split("###", 1)[0]
    assert "| task | sac | isolated-simsr |" in block.split("Group `isolated`:", 1)[1]


def test_the_statistics_line_names_the_probability_of_improvement_only_when_there_is_one(tmp_path):
    for seed in (1, 2):
        make_run(tmp_path / "runs" / f"sac_{seed}", agent="sac", seed=seed, evals=[(2_000_000, 100.0 + seed, 0.2)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=0, poi_reps=20, figures=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "- **Statistics**: run score" in md and "probability of improvement" not in md
    assert not (tmp_path / "rep" / "poi.csv").exists()


def test_report_md_has_no_ln_table_of_sac_ln_alone_beside_isolated_runs(tmp_path):
    # sac-ln is the isolated rows' acting agent; on a task where no other -ln method ran, the "ln" group's
    # per-task table has no row of sac-ln alone (its figures had none already)
    for seed in (1, 2):
        for task in ("cartpole/balance", "walker/walk"):
            make_run(tmp_path / "runs" / f"sacln_{task[:4]}_{seed}", task=task, agent="sac-ln", seed=seed,
                     evals=[(2_000_000, 100.0, 0.2)])
            make_run(tmp_path / "runs" / f"iso_{task[:4]}_{seed}", task=task, agent="isolated-dbc", seed=seed,
                     evals=[(2_000_000, 100.0, 0.3)])
        make_run(tmp_path / "runs" / f"dbcln_{seed}", task="cartpole/balance", agent="dbc-ln", seed=seed,
                 evals=[(2_000_000, 70.0, 0.4)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=0, poi_reps=0, figures=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    block = md.split("### return_id, state/gaussian std=1 dim=32\n", 1)[1].split("###", 1)[0]
    ln_rows = [r for r in block.split("Group `ln`:", 1)[1].split("Group `isolated`:", 1)[0].splitlines()
               if r.startswith("| ") and "---" not in r]
    assert ln_rows == ["| task | sac-ln | dbc-ln |", "| cartpole/balance | 100.0 ± 0.0 | 70.0 ± 0.0 |"], ln_rows
    iso_rows = [r for r in block.split("Group `isolated`:", 1)[1].splitlines() if r.startswith("| ") and "---" not in r]
    assert len(iso_rows) == 3 and iso_rows[2].startswith("| walker/walk | 100.0")


def test_a_metric_only_one_non_main_group_has_still_gets_its_tables(tmp_path):
    # df_id only for the -ln methods (one group, "ln"): report.md's df_id section must still have its tables
    for seed in (1, 2):
        make_run(tmp_path / "runs" / f"sac_{seed}", agent="sac", seed=seed, distraction="none",
                 evals=[(2_000_000, 100.0, "")])
        for agent in ("sac-ln", "dbc-ln"):
            make_run(tmp_path / "runs" / f"{agent}_{seed}", agent=agent, seed=seed, evals=[(2_000_000, 50.0, 0.4)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=100, poi_reps=20, figures=False)
    section = (tmp_path / "rep" / "report.md").read_text().split("### df_id\n", 1)[1].split("###", 1)[0]
    assert "| state/gaussian std=1 dim=32 |" in section and "dbc-ln" in section, section


def test_the_gap_table_lists_settings_in_order_then_methods_in_the_papers_order(tmp_path):
    for dist in ("images", "video"):
        for agent, ood in (("simsr", 450), ("sac", 480)):
            for seed in (1, 2):
                make_run(tmp_path / "runs" / f"{dist}_{agent}_{seed}", agent=agent, seed=seed, obs="pixels",
                         distraction=dist, evals=[(2_000_000, 500.0, 0.2, ood)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", reps=0, poi_reps=0, figures=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    gap = md.split("## ID - OOD reward gap", 1)[1].split("\n## ", 1)[0]
    rows = [[c.strip() for c in ln.split("|")[1:5]] for ln in gap.splitlines() if ln.startswith("| pixels")]
    settings = list(dict.fromkeys(r[0] for r in rows))
    assert len(settings) == 2 and settings[0].startswith("pixels/images"), rows    # the paper's background order
    assert [r[1] for r in rows] == ["sac", "simsr", "sac", "simsr"], rows
    assert [r[3] for r in rows] == ["20.0", "50.0", "20.0", "50.0"]                  # ID 500 - OOD 480 / 450


def test_a_report_into_the_same_folder_removes_what_the_earlier_one_wrote_and_this_one_did_not(tmp_path):
    for agent, v in (("sac", 100), ("dbc", 200)):
        for seed in (1, 2):
            make_run(tmp_path / "runs" / f"{agent}{seed}", agent=agent, seed=seed, steps=1000,
                     evals=[(1000, v + seed, 0.5)])
    out = tmp_path / "rep"
    rp.build_report([tmp_path / "runs"], out, metrics=["return_id"], reps=20, poi_reps=0, figures=True)
    assert (out / "poi.csv").exists() and list((out / "figures").glob("*.png"))
    (out / "my_notes.txt").write_text("mine")              # not the report's: stays
    rep = rp.build_report([tmp_path / "runs"], out, metrics=["return_id"], reps=20, poi_reps=0, figures=False,
                          methods=["sac"])
    assert not (out / "poi.csv").exists() and not list((out / "figures").glob("*.png"))   # one method: no PoI
    assert (out / "my_notes.txt").read_text() == "mine"
    assert {p.name for p in out.iterdir() if p.is_file() and not p.name.startswith(".")} == (
        {Path(f).name for f in rep.files} | {"my_notes.txt"})


def test_methods_takes_a_split_methods_exact_name(tmp_path):
    """'dbc[lambda_M=0.3]' is a method name the report prints; as a glob its brackets are a character class."""
    for seed, lam in ((1, 0.3), (2, 0.5)):
        d = make_run(tmp_path / "runs" / f"dbc{seed}", agent="dbc", seed=seed, steps=1000, evals=[(1000, seed, 0.5)])
        cfg = yaml.safe_load((d / "config.yaml").read_text())
        cfg["agent"]["lambda_M"] = lam
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=20, poi_reps=0,
                          figures=False)
    names = sorted({r.method for r in rep.records})
    assert len(names) == 2 and all(n.startswith("dbc[") for n in names)
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep2", metrics=["return_id"], reps=20, poi_reps=0,
                          figures=False, methods=[names[0]])
    assert {r.method for r in rep.records} == {names[0]}


def test_bad_resample_counts_and_a_bad_update_times_csv_are_refused_before_any_file(tmp_path):
    make_run(tmp_path / "runs" / "s1", steps=1000, evals=[(1000, 1, 0.5)])
    for kw in (dict(reps=-5), dict(poi_reps=-1), dict(reps=2.5)):
        with pytest.raises(ValueError, match="resamples must be an integer >= 0"):
            rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], **kw)
    (tmp_path / "t.csv").write_text("method,ms\nsac,5\n")
    with pytest.raises(ValueError, match="obs"):
        rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], update_times=tmp_path / "t.csv")
    assert not [p for p in (tmp_path / "rep").rglob("*") if p.is_file()]


def test_poi_of_one_run_against_several_has_a_ci_and_says_what_it_resamples(tmp_path):
    make_run(tmp_path / "runs" / "a", agent="sac", steps=1000, evals=[(1000, 1, 0.5)])
    for seed, v in ((1, 0.0), (2, 2.0), (3, 3.0)):
        make_run(tmp_path / "runs" / f"b{seed}", agent="simsr", seed=seed, steps=1000, evals=[(1000, v, 0.5)])
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=50, poi_reps=200,
                    figures=False)
    row = pd.read_csv(tmp_path / "rep" / "poi.csv").set_index("method").loc["simsr"]
    assert row.poi == pytest.approx(2 / 3)           # 2 of simsr's 3 runs beat sac's one
    assert 0 <= row.poi_lo < row.poi_hi <= 1 and "no CI" not in row["flags"]
    assert "one run per task of sac: the CI resamples simsr's runs only" in row["flags"]


def test_a_copy_with_a_score_is_kept_over_a_finished_copy_without_one_and_a_bad_seed_is_unreadable(tmp_path):
    make_run(tmp_path / "runs" / "a_empty", seed=1, steps=1000, evals=[])            # finished, no eval row
    (tmp_path / "runs" / "a_empty" / "summary.json").write_text(json.dumps({"status": "finished", "step": 1000,
                                                                             "budget": 1000}))
    make_run(tmp_path / "runs" / "b_scored", seed=1, steps=1000, evals=[(900, 40, 0.5), (1000, 60, 0.5)],
             status="running")
    make_run(tmp_path / "runs" / "c_badseed", seed="abc", steps=1000, evals=[(1000, 7, 0.5)])
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=20, poi_reps=0,
                          figures=False)
    assert rep.per_task.iloc[0]["mean"] == pytest.approx(60.0) and rep.per_task.iloc[0].seeds == "1"  # window: step 1000
    assert [p for p, why in rep.unreadable if "c_badseed" in p and "seed 'abc' is not an integer" in why]


def test_the_poi_tables_list_settings_in_sweep_order_not_alphabetically(tmp_path):
    for dim in (2, 16, 128):
        for agent, v in (("sac", 10), ("simsr", 20)):
            for seed in (1, 2):
                make_run(tmp_path / "runs" / f"{agent}-{dim}-{seed}", agent=agent, seed=seed, steps=1000,
                         evals=[(1000, v + seed, 0.5)], noise_dim=dim)
    rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=20, poi_reps=20,
                    figures=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    poi = md.split("## Probability of improvement")[1].split("\n## ")[0]
    agg = md.split("## Aggregates over tasks")[1].split("\n## ")[0]
    overview = md.split("## Overview")[1].split("\n## ")[0]
    # "dim=128" sorts before "dim=16" and "dim=2" as text; the sweep's order is 2, 16, 128
    for section in (overview, agg, poi):
        at = [min(section.index(f"dim={d}{end}") for end in (" ", "`") if f"dim={d}{end}" in section)
              for d in (2, 16, 128)]
        assert at == sorted(at), section


def test_each_method_is_drawn_next_to_its_layernorm_variant(tmp_path):
    for agent, v in (("sac", 10), ("sac-ln", 12), ("simsr", 30), ("simsr-ln", 20), ("dbc", 5)):
        for seed in (1, 2):
            make_run(tmp_path / "runs" / f"{agent}-{seed}", agent=agent, seed=seed, steps=1000,
                     evals=[(1000, v + seed, 0.5)])
    rep = rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], reps=20, poi_reps=0)
    settings, bases = rp.ln_pairs(rep.aggregate, "return_id")
    assert bases == ["sac", "simsr"] and len(settings) == 1       # dbc has no -ln run: not paired
    png = tmp_path / "rep" / "figures" / "ln_pairs_return_id.png"
    assert png in rep.files and png.stat().st_size > 0
    assert "figures/ln_pairs_return_id.png" in (tmp_path / "rep" / "report.md").read_text()


def test_the_task_levels_table_lists_state_tasks_before_pixel_tasks_as_the_paper():
    recs = [_rec(t, m, sd, v + sd, setting=f"{obs}-s", obs=obs)
            for obs, t in (("pixels", "cartpole/swingup"), ("state", "walker/run"))
            for m, v in (("sac", 500.0), ("simsr", 900.0)) for sd in (1, 2)]
    lv = rp.task_levels_table(rp.per_task_table(recs, ["return_id"]))
    assert lv.obs.tolist() == ["state", "pixels"]


@pytest.mark.parametrize("csv_text, match", [
    ("method,obs,ms\nsac,state,abc\n", r"line 2 \(sac, state, abc\) needs ms, a finite number > 0"),  # a traceback
    ("method,obs,ms\nsac,state,-2\nsimsr,state,4\n", "needs ms, a finite number > 0"),   # ratio -2.5, silently
    ("method,obs,ms\nsac,state,0\n", "needs ms"),
    ("method,obs,ms\nsac,state,nan\nsac,state,inf\n", r"needs ms, a finite number > 0 \(2 such rows\)"),
    ("method,obs,ms\nsac,stat,5\n", "has obs 'stat', not state or pixels"),            # a new obs, silently
    ("", "not a CSV with columns method, obs, ms"),                                      # named neither flag nor file
])
def test_update_times_rows_are_checked_before_any_file(tmp_path, csv_text, match):
    make_run(tmp_path / "runs" / "s1", steps=1000, evals=[(1000, 1, 0.5)])
    (tmp_path / "t.csv").write_text(csv_text)
    with pytest.raises(ValueError, match=match):
        rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], update_times=tmp_path / "t.csv")
    assert not (tmp_path / "rep").exists()      # not even an empty figures/ folder


def test_huge_resample_counts_a_nan_window_an_empty_out_and_a_missing_sweep_root_are_refused(tmp_path, capsys,
                                                                                             monkeypatch):
    make_run(tmp_path / "runs" / "s1", steps=1000, evals=[(1000, 1, 0.5)])
    for kw in (dict(reps=99999999999), dict(poi_reps=10 ** 7)):     # 745 GiB after every run was read
        with pytest.raises(ValueError, match="more than 1,000,000 bootstrap resamples"):
            rp.build_report([tmp_path / "runs"], tmp_path / "rep", metrics=["return_id"], **kw)
    runs = str(tmp_path / "runs")
    assert rp.main_report([runs, "--out", str(tmp_path / "rep"), "--window", "nan", "nan"]) == 2
    assert "LO and HI must be finite" in capsys.readouterr().err
    monkeypatch.chdir(tmp_path)
    assert rp.main_report([runs, "--out", ""]) == 2 and "--out is empty" in capsys.readouterr().err
    assert rp.main_report([runs, "--out", "rep", "--sweep", "state_noise_std", "--root", "nosuchroot"]) == 2
    assert "--root nosuchroot is not a folder" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists() and not (tmp_path / "report.md").exists()


def test_a_sweep_override_the_trainer_does_not_know_is_refused(tmp_path, capsys):
    """--sweep ... bogus=1 reported every run as missing, exit 0."""
    make_run(tmp_path / "runs" / "s1", steps=1000, evals=[(1000, 1, 0.5)])
    (tmp_path / "root").mkdir()
    assert rp.main_report([str(tmp_path / "runs"), "--out", str(tmp_path / "rep"), "--sweep", "state_noise_std",
                           "bogus=1", "--root", str(tmp_path / "root")]) == 2
    assert "its runs have an invalid config (unknown config key 'bogus'" in capsys.readouterr().err


def test_a_report_into_a_run_folder_is_refused(tmp_path):
    make_run(tmp_path / "runs" / "s1", steps=1000, evals=[(1000, 1, 0.5)])
    before = sorted(p.name for p in (tmp_path / "runs" / "s1").iterdir())
    with pytest.raises(ValueError, match="is a run folder .* e.g. --out .*s1/report"):
        rp.build_report([tmp_path / "runs"], tmp_path / "runs" / "s1", metrics=["return_id"], figures=False)
    assert sorted(p.name for p in (tmp_path / "runs" / "s1").iterdir()) == before
