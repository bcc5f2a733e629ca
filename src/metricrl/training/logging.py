"""Metric sinks: CSV files in the run directory (always), TensorBoard and Weights & Biases (optional).

Nothing here needs a network. W&B runs in offline mode unless the user configured otherwise, in a
background thread behind a bounded queue, so a hung or crashing W&B never blocks or fails a run.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import queue
import threading
import time
from pathlib import Path

import torch

log = logging.getLogger("metricrl")


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class CsvLog:
    """Append-only CSV with a header given, or taken from the first row. With ``extend=True`` a row that
    brings new keys rewrites the file once with the widened header (earlier rows get empty cells), so a
    column that first appears later (a loss term, a return) is never dropped."""

    def __init__(self, path: Path, columns: list[str] | None = None, extend: bool = False):
        self.path = Path(path)
        self.columns = list(columns) if columns else None
        self.extend = extend
        self.rows = 0
        if self.path.exists():
            with self.path.open(newline="") as f:
                reader = csv.reader(f)
                header = next(reader, None)
                self.rows = sum(1 for _ in reader)
            if header:
                self.columns = header

    def append(self, row: dict) -> None:
        if self.columns is None:
            self.columns = list(row)
        elif self.extend:
            extra = [k for k in row if k not in self.columns]
            if extra:
                self._widen(extra)
        new = not self.path.exists() or self.path.stat().st_size == 0
        with self.path.open("a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(self.columns)
            w.writerow([_fmt(row.get(c)) for c in self.columns])
            f.flush()
        self.rows += 1

    def _read(self) -> list[list[str]]:
        with self.path.open(newline="") as f:
            return list(csv.reader(f))

    def _rewrite(self, lines: list[list[str]]) -> None:
        tmp = self.path.with_suffix(".tmp")
        try:
            with tmp.open("w", newline="") as f:
                csv.writer(f).writerows(lines)
            os.replace(tmp, self.path)
        except OSError:   # a full disk: leave no partial temporary file next to the intact original
            tmp.unlink(missing_ok=True)
            raise

    def _widen(self, extra: list[str]) -> None:
        self.columns = self.columns + extra
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        pad = [""] * len(extra)
        self._rewrite([self.columns] + [line + pad for line in self._read()[1:]])

    def truncate(self, rows: int) -> list[int]:
        """Keep the header and the first `rows` rows (resume: drop rows written after the checkpoint). Returns the
        numbers (1-based) of kept rows that were cut short (fewer cells than the header: the file was damaged
        after the checkpoint counted them); they are padded with empty cells, their missing values are lost."""
        if not self.path.exists():
            self.rows = 0
            return []
        lines = self._read()
        if not lines:
            self.rows = 0
            return []
        keep = lines[: rows + 1]
        width = len(keep[0])
        short = [i for i, line in enumerate(keep[1:], 1) if len(line) < width]
        keep = [keep[0]] + [line + [""] * (width - len(line)) for line in keep[1:]]
        self._rewrite(keep)
        self.columns = keep[0]
        self.rows = len(keep) - 1
        return short


class TensorBoardSink:
    def __init__(self, logdir: Path, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        # purge_step: events of earlier writers at steps >= it are hidden (a resumed run logs them again)
        self.writer = SummaryWriter(str(logdir), purge_step=purge_step)

    def log(self, metrics: dict, step: int) -> None:
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        self.writer.close()


class WandbSink:
    """W&B in a daemon thread; `log` never blocks (drops when the queue is full)."""

    def __init__(self, project: str, run_dir: Path, config: dict, name: str):
        self.q: queue.Queue = queue.Queue(maxsize=1000)
        self.failed = False
        self.dropped = 0
        os.environ.setdefault("WANDB_MODE", "offline")
        run_id = self.run_id(Path(run_dir))
        self.thread = threading.Thread(target=self._work, args=(project, run_dir, config, name, run_id), daemon=True)
        self.thread.start()

    @staticmethod
    def run_id(run_dir: Path) -> str:
        """This run folder's W&B id: random, made once and kept in ``<run>/wandb_id`` so that a resume continues
        the same W&B run and two folders never share one (an id from the path did, for ``out=runs/a`` launched
        from two working directories)."""
        path = Path(run_dir) / "wandb_id"
        try:
            rid = path.read_text().strip()
            if rid:
                return rid
        except OSError:
            pass
        import uuid

        # a run started by an older version (it has a checkpoint, no id file) keeps the id it was logged under
        legacy = (Path(run_dir) / "checkpoint").is_dir()
        rid = str(run_dir).replace("/", "-")[-64:] if legacy else uuid.uuid4().hex[:16]
        try:
            path.write_text(rid + "\n")
        except OSError:
            pass
        return rid

    def _work(self, project, run_dir, config, name, run_id):
        try:
            import wandb

            run = wandb.init(project=project, dir=str(run_dir), config=config, name=name, resume="allow", id=run_id)
            while True:
                item = self.q.get()
                if item is None:
                    break
                run.log(item[0], step=item[1])
            run.finish()
        except ImportError:
            self.failed = True
            log.warning("Weights & Biases disabled: wandb is not installed (pip install wandb, or the extra "
                        "metricrl[wandb]); the run goes on with its CSV files")
        except Exception as e:  # never fail the run because of W&B
            self.failed = True
            log.warning("Weights & Biases disabled: %s", str(e).strip() or type(e).__name__)

    def log(self, metrics: dict, step: int) -> None:
        if self.failed:
            return
        try:
            self.q.put_nowait((dict(metrics), step))
        except queue.Full:
            self.dropped += 1

    def close(self, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        try:  # wait for room: with put_nowait a full queue lost the stop item and finish() never ran
            self.q.put(None, timeout=timeout)
        except queue.Full:
            pass
        self.thread.join(max(0.0, deadline - time.monotonic()))
        if self.failed:
            return
        if self.thread.is_alive():
            log.warning("Weights & Biases did not finish within %.0f s (hung in init, log or finish?): its run may "
                        "miss data; the CSV files are complete%s", timeout,
                        f" ({self.dropped} log calls dropped)" if self.dropped else "")
        elif self.dropped:
            log.warning("Weights & Biases fell behind: %d log calls were dropped; the CSV files are complete",
                        self.dropped)


class Sinks:
    """Fan-out to the optional sinks; a failing sink is disabled with one warning."""

    def __init__(self, run_dir: Path, cfg, config_dict: dict, purge_step: int | None = None):
        self.sinks = []
        if cfg.tensorboard:
            try:
                self.sinks.append(TensorBoardSink(Path(run_dir) / "tb", purge_step))
            except Exception as e:
                log.warning("TensorBoard disabled: %s (pip install tensorboard); the run goes on with its CSV "
                            "files", e)
        if cfg.wandb:
            self.sinks.append(WandbSink(cfg.wandb_project, Path(run_dir), config_dict, name=str(run_dir)))

    def log(self, metrics: dict, step: int) -> None:
        for s in list(self.sinks):
            try:
                s.log(metrics, step)
            except Exception as e:
                log.warning("metric sink %s disabled: %s", type(s).__name__, e)
                self.sinks.remove(s)

    def close(self) -> None:
        for s in self.sinks:
            try:
                s.close()
            except Exception:
                pass


class LossWindow:
    """Running sums of the update's loss terms over one train.csv row, kept on the device.

    One stacked add per update instead of one add and one ``isfinite`` per term (the update returns 8-20
    scalars; on CPU each tiny op costs a few microseconds). Updates that return different term sets (an
    actor step every second update) are summed in separate groups, so every term is averaged over the
    updates that produced it. A NaN or inf in any term makes its sum non-finite, which :meth:`finite`
    checks with one host sync.
    """

    def __init__(self):
        self.groups: dict[tuple[str, ...], list] = {}  # term names -> [sums (stacked), count]

    def add(self, terms: dict) -> None:
        keys = tuple(terms)
        vals = torch.stack(tuple(terms.values()))
        g = self.groups.get(keys)
        if g is None:
            self.groups[keys] = [vals, 1]
        else:
            g[0] += vals
            g[1] += 1

    @property
    def count(self) -> int:
        return sum(c for _, c in self.groups.values())

    def finite(self) -> bool:
        return all(bool(torch.isfinite(s).all()) for s, _ in self.groups.values())

    def nonfinite_terms(self) -> list[str]:
        bad = set()
        for keys, (s, _) in self.groups.items():
            bad.update(k for k, ok in zip(keys, torch.isfinite(s).tolist()) if not ok)
        return sorted(bad)

    def means(self) -> dict[str, float]:
        """Per-term means (one host sync per group)."""
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        for keys, (s, c) in self.groups.items():
            for k, v in zip(keys, s.tolist()):
                sums[k] = sums.get(k, 0.0) + v
                counts[k] = counts.get(k, 0) + c
        return {k: sums[k] / counts[k] for k in sums}

    def clear(self) -> None:
        self.groups = {}

    def state_dict(self) -> list:
        return [(list(k), s.detach().cpu(), c) for k, (s, c) in self.groups.items()]

    def load_state_dict(self, state, device) -> None:
        self.groups = {tuple(k): [s.to(device), c] for k, s, c in state}
