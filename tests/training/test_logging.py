"""Metric sinks: CSV append/truncate, TensorBoard files, a hung W&B never blocks."""

from __future__ import annotations

import csv
import sys
import threading
import time
import types

from metricrl.training.logging import CsvLog, WandbSink


def test_csv_append_truncate_and_reopen(tmp_path):
    p = tmp_path / "x.csv"
    log = CsvLog(p, ["step", "a", "b"])
    for i in range(5):
        log.append({"step": i, "a": i * 0.5, "b": None if i % 2 else float("nan")})
    assert log.rows == 5
    rows = list(csv.DictReader(p.open()))
    assert [r["step"] for r in rows] == ["0", "1", "2", "3", "4"] and rows[1]["b"] == "" and rows[0]["b"] == ""
    log = CsvLog(p)  # reopen: header and row count from the file
    assert log.columns == ["step", "a", "b"] and log.rows == 5
    log.truncate(2)
    log.append({"step": 9, "a": 1.0})
    assert [r["step"] for r in csv.DictReader(p.open())] == ["0", "1", "9"]


def test_csv_widens_its_header_for_keys_that_appear_later(tmp_path):
    p = tmp_path / "t.csv"
    log = CsvLog(p, extend=True)
    log.append({"step": 1, "ret": None})             # e.g. a row before the first update
    log.append({"step": 2, "ret": 5.0, "loss": 0.25})
    log.append({"step": 3, "loss": 0.5})
    with p.open(newline="") as f:
        lines = list(csv.reader(f))
    assert lines == [["step", "ret", "loss"], ["1", "", ""], ["2", "5.0", "0.25"], ["3", "", "0.5"]]
    log = CsvLog(p, extend=True)                       # reopen (resume) and truncate keep the wide header
    log.truncate(1)
    assert log.columns == ["step", "ret", "loss"] and log.rows == 1
    fixed = CsvLog(tmp_path / "f.csv", ["step"])       # without extend, the header stays as given
    fixed.append({"step": 1, "x": 2})
    assert (tmp_path / "f.csv").read_text().split() == ["step", "1"]


def test_hung_wandb_never_blocks(monkeypatch, tmp_path, caplog):
    release = threading.Event()
    fake = types.ModuleType("wandb")
    fake.init = lambda **kw: release.wait(60)  # a W&B that never comes up
    monkeypatch.setitem(sys.modules, "wandb", fake)
    sink = WandbSink("p", tmp_path, {}, name="run")
    t = time.time()
    for i in range(5000):  # more than the queue holds
        sink.log({"x": float(i)}, i)
    with caplog.at_level("WARNING", logger="metricrl"):
        sink.close(timeout=0.2)
    assert time.time() - t < 2.0
    assert "did not finish within 0 s" in caplog.text and "4000 log calls dropped" in caplog.text
    release.set()


def test_wandb_run_id_is_per_run_folder_and_kept_for_the_resume(monkeypatch, tmp_path):
    """The id is random per folder (not derived from a possibly relative path) and the same after a resume."""
    seen = []
    fake = types.ModuleType("wandb")

    class Run:
        def log(self, *a, **k):
            pass

        def finish(self):
            pass

    fake.init = lambda **kw: seen.append(kw["id"]) or Run()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    a, b = tmp_path / "a" / "runs" / "x", tmp_path / "b" / "runs" / "x"   # the same out=runs/x from two folders
    for d in (a, b, a):
        d.mkdir(parents=True, exist_ok=True)
        sink = WandbSink("p", d, {}, name="runs/x")
        sink.close(timeout=5)
    assert seen[0] == seen[2] != seen[1] and len(seen[0]) == 16
    assert (a / "wandb_id").read_text().strip() == seen[0]


def test_crashing_wandb_is_disabled(monkeypatch, tmp_path):
    fake = types.ModuleType("wandb")

    def boom(**kw):
        raise RuntimeError("no network")

    fake.init = boom
    monkeypatch.setitem(sys.modules, "wandb", fake)
    sink = WandbSink("p", tmp_path, {}, name="run")
    sink.thread.join(5)
    assert sink.failed
    sink.log({"x": 1.0}, 0)  # no error
    sink.close(timeout=0.1)


def test_missing_wandb_says_how_to_install_it(monkeypatch, tmp_path, caplog):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError
    with caplog.at_level("WARNING", logger="metricrl"):
        sink = WandbSink("p", tmp_path, {}, name="run")
        sink.thread.join(5)
    assert sink.failed and "pip install wandb" in caplog.text
    sink.close(timeout=0.1)


def test_tensorboard_sink_writes_events(tmp_path):
    from metricrl.training.logging import TensorBoardSink

    sink = TensorBoardSink(tmp_path / "tb")
    sink.log({"eval/return_id": 12.5, "skip": float("nan")}, 100)
    sink.close()
    assert any(f.name.startswith("events.out.tfevents") for f in (tmp_path / "tb").iterdir())


def test_a_full_queue_still_lets_wandb_finish(monkeypatch, tmp_path):
    """W&B slower than the run fills the queue; at close the stop item waits for room (it was dropped, so
    run.finish() never ran and the worker blocked for good)."""
    finished, gate = threading.Event(), threading.Event()
    fake = types.ModuleType("wandb")

    class Run:
        def log(self, *a, **k):
            gate.wait(5)

        def finish(self):
            finished.set()

    fake.init = lambda **kw: Run()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    sink = WandbSink("p", tmp_path, {}, name="run")
    for i in range(1500):
        sink.log({"x": float(i)}, i)
    threading.Timer(0.3, gate.set).start()   # W&B catches up shortly after the run ends
    sink.close(timeout=5)
    assert finished.is_set() and not sink.thread.is_alive()


def test_a_run_from_before_the_id_file_keeps_its_old_wandb_id(monkeypatch, tmp_path):
    run = tmp_path / "runs" / "x"
    (run / "checkpoint").mkdir(parents=True)
    assert WandbSink.run_id(run) == str(run).replace("/", "-")[-64:]
    assert (run / "wandb_id").read_text().strip() == str(run).replace("/", "-")[-64:]


def test_a_header_widening_that_fails_on_a_full_disk_leaves_no_temporary_file(tmp_path, monkeypatch):
    import pytest

    import errno
    import os

    from metricrl.training.logging import CsvLog

    log = CsvLog(tmp_path / "train.csv", extend=True)
    log.append({"step": 1, "a": 1.0})

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError, match="No space left"):
        log.append({"step": 2, "a": 2.0, "b": 3.0})       # widens the header: a rewrite through train.tmp
    assert not (tmp_path / "train.tmp").exists()
    assert (tmp_path / "train.csv").read_text().splitlines() == ["step,a", "1,1.0"]   # the original intact
