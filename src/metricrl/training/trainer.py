"""The training loop of the paper's protocol (reference-facts §2; decisions #1, #3, #16).

One iteration steps all parallel envs once (N transitions). After `init_steps` random transitions comes
one burst of `init_updates` gradient updates, then `replay_ratio` updates per transition through a
fractional accumulator. Evaluation (returns and denoising factor, ID and OOD) and checkpoints happen at
episode boundaries, where every parallel env truncates together.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml

from metricrl.agents import Batch
from metricrl.training import checkpoint as ckpt
from metricrl.training.checks import warn_agent_settings, warn_eval_cadence, warn_precision, warn_run_settings
from metricrl.training.config import (
    ConfigError, TrainConfig, as_config, default_out, env_settings, load_run_config, media_abspaths, replay_capacity,
    resolve_agent_spec, resolved_log_every, save_yaml, to_dict,
)
from metricrl.training.host import check_replay_memory, default_threads, human_size, out_of_memory, pick_device
from metricrl.training.logging import CsvLog, LossWindow, Sinks
from metricrl.training.run_folder import (
    check_media_folders, check_task_settings, finished_step, run_differences, write_fix, write_summary,
)
from metricrl.training.scoring import EVAL_COLUMNS, make_eval_envs, score_agent

log = logging.getLogger("metricrl")


def _on_terminal() -> bool:
    """stderr is a terminal (the progress bar) rather than a file or pipe (a log line per evaluation). A terminal
    that reports 0 columns (`script -c`, some CI ptys) cannot draw a bar: log lines there too."""
    try:
        if not sys.stderr.isatty():
            return False
    except (AttributeError, ValueError):  # replaced by an object without isatty, or closed
        return False
    try:
        return os.get_terminal_size(sys.stderr.fileno()).columns > 0
    except (OSError, ValueError, AttributeError):
        return True  # a terminal whose size is unknown: tqdm falls back to its default width


class DivergenceError(RuntimeError):
    """A loss became NaN or inf; the last checkpoint (from before) is kept."""


class DiskFullError(RuntimeError):
    """Writing the run's files failed for lack of space; the last complete checkpoint is intact."""


class Preempted(RuntimeError):
    """SIGTERM/SIGUSR1/SIGUSR2 received; a checkpoint was written and the run can be resumed."""


@dataclass
class Counters:
    step: int = 0  # transitions, summed over parallel envs
    episodes: int = 0
    update_acc: float = 0.0  # fractional update accumulator
    burst_done: bool = False
    next_eval: int = 0
    wall_time: float = 0.0  # seconds of training wall time before this process
    eval_rows: int = 0
    train_rows: int = 0
    deferred_updates: int = 0  # updates a pre-emption put off (paid first on resume)
    last_eval_step: int = -1
    row_owed: bool = False     # (checkpoints of older versions) a train.csv row owed at the pre-emption's step
    # train.csv rows a pre-emption put off, in order: {"step", "before" (owed updates that precede the row),
    # "episode_return", "steps_per_s"}; the resume writes each after its updates, with its own step
    rows_owed: list = field(default_factory=list)


class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.spec = resolve_agent_spec(cfg)
        warn_agent_settings(cfg, self.spec)
        self.run_dir = Path(cfg.out or default_out(cfg)).expanduser()  # out=~/runs/x: zsh and quotes keep the ~
        self.config_dict = to_dict(cfg, self.spec)
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # before any env or agent is built
            raise ConfigError(f"out={cfg.out or self.run_dir}: cannot create the run folder {self.run_dir} "
                              f"({e.strerror or e}); pass an out=<dir> you can write to") from None
        cfg_path = self.run_dir / "config.yaml"
        self._new_config = not cfg_path.exists()  # removed again if the start-up fails (see _run)
        self._loaded: tuple[dict, Path] | None = None  # the checkpoint state, once loaded before the set-up
        if cfg_path.exists():
            diffs = run_differences(load_run_config(cfg_path), self.config_dict)
            if diffs:
                raise ConfigError(
                    f"{self.run_dir} holds a run with a different configuration ({'; '.join(diffs)}); "
                    "pass a new out=<dir> or delete that folder")
            check_media_folders(self.run_dir, cfg)
        check_task_settings(self.run_dir, cfg)   # resolved.yaml: config.yaml does not hold the task's settings
        self.ckpt_dir = self.run_dir / "checkpoint"
        self._check_replay_kept()
        # unchanged: not rewritten (a read-only copy of a finished run then says "nothing to do")
        if self._new_config or cfg_path.read_text(errors="replace") != yaml.safe_dump(self.config_dict, sort_keys=False):
            try:
                save_yaml(self.config_dict, cfg_path)
            except OSError as e:
                with contextlib.suppress(OSError):
                    cfg_path.with_suffix(".tmp").unlink(missing_ok=True)
                # only runtime keys differ (out= by another path, threads=): a finished run has nothing to write
                if self._new_config or self._finished_step() is None:
                    raise ConfigError(f"cannot write {cfg_path} ({e.strerror or e}); {write_fix(e)}") from None
        self._signal = None

    # ------------------------------------------------------------------ set-up
    def _build(self) -> None:
        from metricrl.agents import make_agent
        from metricrl.envs import get_task, make_vector
        from metricrl.training.replay import ReplayBuffer

        cfg = self.cfg
        # before any parallel op of this process starts torch's worker threads: they inherit the FP mode
        torch.set_flush_denormal(cfg.flush_denormal)
        torch.set_num_threads(cfg.threads or default_threads())
        warn_run_settings(cfg)
        torch.manual_seed(cfg.seed)
        self.device = pick_device(cfg.device)
        self.task = get_task(cfg.task)
        settings = env_settings(cfg)
        self.action_repeat = cfg.action_repeat or self.task.action_repeat
        with out_of_memory("the envs", "num_envs, eval_episodes, noise_dim or num_frames"):
            self.env = make_vector(cfg.task, obs=cfg.obs, distraction=cfg.distraction, seed=cfg.seed,
                                   num_envs=cfg.num_envs, split="train", **settings)
            self.eval_id, self.eval_ood = make_eval_envs(cfg, settings)
        self.episode_len = int(cfg.max_episode_steps or math.ceil(1000 / self.action_repeat))
        self.eval_every = int(cfg.eval_every or 50 * self.episode_len)
        warn_eval_cadence(cfg, self.eval_every, self.episode_len)
        with out_of_memory("the agent's networks", "agent.hidden_dim, agent.feature_dim or agent.model_hidden_dim"):
            self.agent = make_agent(self.spec, obs_shape=tuple(self.env.obs_shape), action_dim=self.env.action_dim,
                                    action_repeat=self.action_repeat, device=str(self.device),
                                    precision=cfg.precision)
        warn_precision(cfg, self.device)
        pixels = cfg.obs == "pixels"
        # Short runs get a buffer no larger than their budget; a resumed run keeps its buffer's capacity
        # (raising `steps` later then evicts the oldest transitions beyond the original budget).
        capacity = replay_capacity(cfg)
        manifest = self.ckpt_dir / "replay" / "manifest.json"
        if manifest.exists() and ckpt.has_state(self.ckpt_dir):
            try:
                old = json.loads(manifest.read_text())["config"]["capacity"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise ConfigError(f"the replay checkpoint's {manifest} cannot be read ({type(e).__name__}: {e}); "
                                  "the replay buffer cannot be restored: pass a new out=<dir> to start over") from None
            if old != capacity:
                log.warning("resuming with the checkpoint's replay capacity %d (this budget would use %d)",
                            old, capacity)
                capacity = old
        geometry = dict(num_envs=cfg.num_envs, obs_shape=tuple(self.env.obs_shape), action_dim=self.env.action_dim,
                        frame_stack=3 if pixels else 1, obs_dtype=np.uint8 if pixels else np.float32,
                        min_episode_len=self.episode_len)
        # before the arrays exist: without a cgroup limit the kernel refuses an np.empty over RAM + swap
        # outright (a MemoryError traceback), so the check that suggests a capacity must come first
        check_replay_memory(capacity, ReplayBuffer.nbytes_for(capacity, **geometry))
        try:
            self.buffer = ReplayBuffer(capacity=capacity, **geometry)
        except MemoryError as e:
            raise ConfigError(f"the replay buffer of {capacity:,} transitions cannot be allocated ({e}); pass a "
                              "smaller replay_capacity=") from None
        self._check_disk()
        # batches per replay draw on CPU (~64 MB at most); CUDA keeps its pinned per-batch double buffer
        per_batch = 2 * cfg.batch_size * int(np.prod(self.env.obs_shape)) * (1 if pixels else 4)
        self._batches_per_draw = 1 if self.device.type == "cuda" else max(1, (64 << 20) // per_batch)
        self.rng = np.random.default_rng([cfg.seed, 1])  # warm-up actions and replay sampling
        self.counters = Counters(next_eval=0 if cfg.eval_at_start else self.eval_every)
        self.eval_log = CsvLog(self.run_dir / "eval.csv", EVAL_COLUMNS)
        self.train_log = CsvLog(self.run_dir / "train.csv", extend=True)
        # config.yaml keeps what was asked (null = auto, so that a resume compares like with like); this is what
        # the nulls / auto values became for this task, obs type and machine
        resolved = {"action_repeat": int(self.action_repeat) if float(self.action_repeat).is_integer()
                    else float(self.action_repeat), "episode_steps": self.episode_len,
                    "camera_id": int(self.task.camera_id),
                    "eval_every": self.eval_every, "log_every": resolved_log_every(cfg),
                    "replay_capacity": int(capacity),
                    "threads": torch.get_num_threads(), "device": str(self.device),
                    "obs_shape": [int(x) for x in self.env.obs_shape], "action_dim": int(self.env.action_dim),
                    "agent": self.agent.resolved(), **media_abspaths(cfg)}
        try:
            save_yaml(resolved, self.run_dir / "resolved.yaml")
        except OSError as e:  # informational: a full disk shows up (with its message) at the first checkpoint
            log.warning("cannot write %s: %s", self.run_dir / "resolved.yaml", e)

    def _check_disk(self) -> None:
        import shutil

        try:
            free = shutil.disk_usage(self.run_dir).free
        except OSError:
            return
        need = self.buffer.nbytes
        written = self.buffer.checkpoint_bytes(self.ckpt_dir / "replay")  # what a resumed run already has
        # state.pt, state.prev.pt and one temporary copy while writing: ~3x the trainer state (its size where a
        # checkpoint exists, else weights + Adam moments), less the two a resumed run already has
        files = [self.ckpt_dir / n for n in (ckpt.STATE, ckpt.PREVIOUS)]
        have = [f.stat().st_size for f in files if f.is_file()]
        one = have[0] if have else 3 * sum(p.numel() * p.element_size() for p in self.agent.nets.parameters())
        state_more = max(0, 3 * one - sum(have))
        if need - written + state_more > free:
            log.warning("checkpoints will write the replay buffer and the trainer state to %s (up to %s more: %s "
                        "of replay, %s of state.pt / state.prev.pt / a temporary copy) and %s is free there: a "
                        "checkpoint will fail once the disk is full; free space or pass another out=", self.run_dir,
                        human_size(need - written + state_more), human_size(need - written), human_size(state_more), human_size(free))

    # ------------------------------------------------------------------ checkpoints
    def _state(self) -> dict:
        return {
            "config": self.config_dict,  # what trained it: checked on resume even if config.yaml is gone
            "counters": {**self.counters.__dict__, "rows_owed": [dict(r) for r in self.counters.rows_owed]},
            "agent": self.agent.checkpoint_state(),
            "rng": ckpt.generator_state(self.rng),
            "global_rng": ckpt.global_rng_state(),
            "env": self.env.get_state(),
            "train_episode_returns": list(self.recent_returns),
            "buffer": self.buffer.state_dict(),
            "replay_save_id": self.buffer.save_id,  # the replay generation this state goes with
            "train_window": self.window.state_dict(),
        }

    def save_checkpoint(self) -> None:
        bad = self.agent.nonfinite_parameters()
        if bad:  # never checkpoint a diverged agent: the last checkpoint stays the last good one
            self._raise_diverged(f"non-finite weights {bad[:6]}{' ...' if len(bad) > 6 else ''}")
        t = time.time()
        self.ckpt_dir.mkdir(exist_ok=True)
        # bank this process's training time and restart its clock (else later _wall() counts it twice)
        self.counters.wall_time += t - self._t0
        self._t0 = t
        self.counters.eval_rows = self.eval_log.rows
        self.counters.train_rows = self.train_log.rows
        self.buffer.save(self.ckpt_dir / "replay")
        ckpt.save_state(self._state(), self.ckpt_dir)
        self._last_ckpt = time.time()
        self._last_ckpt_step = self.counters.step
        self._write_summary("running")  # progress for monitors: the step of the newest checkpoint
        log.info("checkpoint at step %d (%.1fs)", self.counters.step, time.time() - t)

    def _try_resume(self) -> bool:
        if not ckpt.has_state(self.ckpt_dir):
            return False
        state, path = self._loaded or self._load_state()
        self._loaded = None  # its tensors are not kept once resumed
        try:
            return self._resume_from(state, path)
        except ConfigError:
            if self._new_config:  # ours, written just now: the run's original command must find no other
                (self.run_dir / "config.yaml").unlink(missing_ok=True)
            raise

    def _load_state(self) -> tuple[dict, Path]:
        try:
            return ckpt.load_state(self.ckpt_dir)
        except ckpt.CheckpointError as e:
            raise ConfigError(str(e)) from None

    def _check_checkpoint_config(self) -> None:
        """config.yaml was missing but a checkpoint is there: the checkpoint's config must be this command's, checked
        before the set-up writes resolved.yaml (a refused command must leave the run's files as they were). The
        state loaded here is the one the resume then uses."""
        try:
            self._loaded = self._load_state()
        except ConfigError:
            return  # the resume says why
        try:
            self._refuse_other_config(self._loaded[0])
        except ConfigError:
            (self.run_dir / "config.yaml").unlink(missing_ok=True)
            raise

    def _refuse_other_config(self, state: dict) -> None:
        """A checkpoint trained with another configuration than this command's (config.yaml deleted, or edited, and
        another seed or setting rerun) is refused, naming the differences."""
        diffs = run_differences(state["config"], self.config_dict) if "config" in state else []
        if diffs:
            raise ConfigError(
                f"the checkpoint in {self.ckpt_dir} was trained with another configuration ({'; '.join(diffs)}) "
                f"than this command's; config.yaml {'was missing' if self._new_config else 'was edited'}. Rerun "
                "the run's original command (the values on the left), or pass a new out=<dir>")

    def _previous_state(self, path: Path) -> dict | None:
        """``state.prev.pt`` when ``path`` is the newer state and the previous one loads, else None."""
        prev = self.ckpt_dir / ckpt.PREVIOUS
        if Path(path).name == ckpt.PREVIOUS or not prev.is_file():
            return None
        try:
            return ckpt.load(prev)
        except Exception:  # noqa: BLE001 - unreadable too: the error of the newer one is the one to show
            return None

    def _resume_from(self, state: dict, path: Path) -> bool:
        self._refuse_other_config(state)
        self.counters = Counters(**state["counters"])
        try:
            self.agent.load_checkpoint_state(state["agent"])
        except ValueError as e:  # another method's or spec's checkpoint (an older one, without its config)
            raise ConfigError(f"the checkpoint in {self.ckpt_dir} does not fit this command's agent "
                              f"({str(e).splitlines()[0]}): rerun the run's original command, or pass a new "
                              "out=<dir>") from e
        except (RuntimeError, KeyError) as e:  # parameter shapes / names of another metricrl version
            raise ConfigError(
                f"the checkpoint in {self.ckpt_dir} does not fit this version's networks ({str(e).splitlines()[0]}); "
                "it was written by an incompatible metricrl version: pass a new out=<dir> to start over") from e
        ckpt.set_generator_state(self.rng, state["rng"])
        ckpt.set_global_rng_state(state["global_rng"])
        self.env.set_state(state["env"])
        from metricrl.training.replay import ReplayCheckpointError

        try:
            self.buffer.load(self.ckpt_dir / "replay", save_id=state.get("replay_save_id"))
        except ReplayCheckpointError as e:
            prev = self._previous_state(path)
            if prev is None or prev.get("replay_save_id") == state.get("replay_save_id"):
                raise ConfigError(str(e)) from None
            # a corrupt segment of the newest replay generation: the one before (the state before's) may be whole
            log.warning("%s; resuming from %s (step %d) and its replay generation instead", str(e).split("; ")[0],
                        ckpt.PREVIOUS, prev["counters"]["step"])
            try:
                ok = self._resume_from(prev, self.ckpt_dir / ckpt.PREVIOUS)
            except ConfigError as e2:
                raise ConfigError(f"{e} (the checkpoint before cannot be resumed either: {e2})") from None
            # the newer state went with the replay generation the load just dropped: the state resumed becomes the
            # current one, or a kill before the next checkpoint would resume that state on this replay
            os.replace(self.ckpt_dir / ckpt.PREVIOUS, self.ckpt_dir / ckpt.STATE)
            if Path(path).name != ckpt.STATE:
                Path(path).unlink(missing_ok=True)
            return ok
        except ValueError as e:  # a buffer of another task / obs shape
            raise ConfigError(str(e)) from None
        self._rewind_buffer(state["buffer"])
        self.recent_returns = list(state.get("train_episode_returns", []))
        self.window.load_state_dict(state["train_window"], self.device)
        # Rows written after the checkpoint are produced again: drop them so none is duplicated.
        for csv_log, want in ((self.eval_log, self.counters.eval_rows), (self.train_log, self.counters.train_rows)):
            short = csv_log.truncate(want)
            if short:   # a hand edit, a copy cut off: the checkpoint counted these rows whole
                log.warning("%s: row(s) %s cut short since the checkpoint at step %d counted them (fewer cells than "
                            "the header); padded with empty cells, their missing values are lost (restore the file "
                            "from a copy to keep them)", csv_log.path, ", ".join(map(str, short)), self.counters.step)
        for csv_log, want in ((self.eval_log, self.counters.eval_rows), (self.train_log, self.counters.train_rows)):
            if csv_log.rows < want:  # deleted or edited by hand since: those rows are not produced again
                log.warning("%s holds %d rows, the checkpoint at step %d was taken after %d: %d row(s) were "
                            "deleted since and will be missing from it (restore the file from a copy to keep them)",
                            csv_log.path, csv_log.rows, self.counters.step, want, want - csv_log.rows)
        log.info("resumed %s at step %d (%d grad steps, %d transitions in replay)", self.run_dir,
                 self.counters.step, self.agent.grad_steps, len(self.buffer))
        return True

    def _rewind_buffer(self, saved: dict) -> None:
        """The last resort when the replay generation of the state is gone (e.g. a checkpoint of an older
        version, or state.pt lost after two more replay saves): the replay is ahead of the state.

        Rewind its counters to the state's; transitions whose slots the newer save overwrote are dropped
        from the valid range (never served corrupted), and the deterministic rerun re-adds the rest (exact
        only while the ring has not wrapped). Normally ``buffer.load(save_id=...)`` restores the exact one.
        """
        now = self.buffer.state_dict()
        if now["t_count"] == saved["t_count"]:
            return
        log.warning("replay checkpoint is ahead of the trainer state (killed mid-checkpoint): rewinding "
                    "%d -> %d transitions per env", now["t_count"], saved["t_count"])
        rows = self.buffer._T  # ring rows per env
        saved = dict(saved, lo=max(int(saved["lo"]), int(now["t_count"]) - rows))
        self.buffer.load_state_dict(saved)

    # ------------------------------------------------------------------ signals
    def _on_signal(self, signum, frame):
        if signum == signal.SIGINT:
            if self._signal == signal.SIGINT:  # a second Ctrl-C: stop now, as Python would
                raise KeyboardInterrupt
            log.warning("Ctrl-C: stopping at the end of this episode with a checkpoint (rerun the same command to "
                        "resume); press Ctrl-C again to stop now and lose the work since the last checkpoint")
        elif signum == signal.SIGHUP:  # no terminal any more: the progress bar's writes would fail the run
            if getattr(self, "_bar", None) is not None:
                self._bar.disable = True
            log.warning("SIGHUP (terminal closed): checkpointing at the end of this episode; rerun the same "
                        "command to resume (run under nohup, tmux or screen to keep training instead)")
        else:
            log.warning("%s: checkpointing at the end of this episode", _signal_name(signum))
        self._signal = signum

    def _install_signals(self):
        self._old_handlers = {}
        # SIGUSR1/SIGUSR2: what sbatch --signal sends before a time limit (submitit: USR2 to every process of the job)
        for sig in (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2, signal.SIGINT, signal.SIGHUP):
            # SIGHUP: the terminal (an ssh session) went away. Under nohup it is ignored: keep it so.
            if sig == signal.SIGHUP and signal.getsignal(sig) == signal.SIG_IGN:
                continue
            try:
                self._old_handlers[sig] = old = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread
                continue
            early = getattr(old, "received", None)  # metricrl.cli.EarlySignal: one came during start-up
            if early is not None and self._signal is None:
                log.warning("%s during start-up: checkpointing at the end of the first episode", _signal_name(early))
                self._signal = early

    def _restore_signals(self):
        for sig, h in getattr(self, "_old_handlers", {}).items():
            signal.signal(sig, h)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict:
        row = {"step": self.counters.step, "frames": self.counters.step * self.action_repeat,
               "grad_steps": self.agent.grad_steps,
               **score_agent(self.agent, self.eval_id, self.eval_ood, self.cfg, self.device, self.counters.step)}
        row["wall_time"] = self._wall()
        self.eval_log.append(row)
        self.counters.last_eval_step = self.counters.step
        self.sinks.log({f"eval/{k}": v for k, v in row.items() if k != "step"}, self.counters.step)
        return row

    # ------------------------------------------------------------------ main loop
    def _wall(self) -> float:
        return self.counters.wall_time + (time.time() - self._t0)

    def _updates_due(self) -> int:
        c = self.counters
        if c.step < self.cfg.init_steps:
            return 0
        if not c.burst_done:
            c.burst_done = True
            return self.cfg.init_updates
        c.update_acc += self.cfg.num_envs * self.cfg.replay_ratio
        n = int(c.update_acc)
        c.update_acc -= n
        return n

    def _updates(self, n: int) -> int:
        """Up to n gradient updates; on CPU their batches come from one draw and one gather (i.i.d. uniform either
        way), at most ~64 MB of batch at a time. A pre-emption signal stops them (a 1,000-update pixel burst takes
        minutes, more than a cluster's grace period): returns how many were done."""
        B, chunk = self.cfg.batch_size, self._batches_per_draw
        done = 0
        for i0 in range(0, n, chunk):
            if self._signal is not None:
                break
            m = min(chunk, n - i0)
            b = self.buffer.sample_torch(m * B, self.rng, self.device)
            for j in range(m):
                if self._signal is not None:
                    break
                sl = slice(j * B, (j + 1) * B)
                terms = self.agent.update(Batch(b["obs"][sl], b["action"][sl], b["reward"][sl], b["next_obs"][sl]))
                self.window.add(terms)
                done += 1
        return done

    def _settle_preemption(self) -> None:
        """A pre-empted attempt stopped owing updates (``deferred_updates``), maybe the train.csv row they belong
        to and the evaluation due where it stopped: do them first, in the uninterrupted run's order (updates, the
        row, then the evaluation), so that a pre-empted run ends with the same updates, rows and eval steps. A
        signal during this stops again at once (``_preempt``), owing the rest."""
        c = self.counters
        if c.update_acc >= 1:  # a checkpoint of an older version folded the owed updates into the accumulator
            c.deferred_updates += int(c.update_acc)
            c.update_acc -= int(c.update_acc)
        owed = c.deferred_updates
        while c.rows_owed:  # each owed row after the updates that preceded it, with the step it was due at
            self._pay_owed(c.rows_owed[0]["before"])
            if self._signal is not None:
                self._preempt()
            self._log_train(0.0, 0, owed=c.rows_owed.pop(0))
        t = time.time()
        self._pay_owed(c.deferred_updates)
        if self._signal is not None:
            self._preempt()
        if c.row_owed:
            self._log_train(time.time() - t, 0)
            c.row_owed = False
        if owed:  # the episode boundary's check, before its evaluation (NaN actions would make the env raise)
            self._raise_if_diverged()
        if c.step > 0 and c.next_eval <= c.step and c.last_eval_step != c.step:
            self.evaluate()
            while c.next_eval <= c.step:
                c.next_eval += self.eval_every

    def _pay_owed(self, n: int) -> None:
        """Do ``n`` of the owed updates (fewer if a signal stops them), keeping the owed rows' counts in step."""
        done = self._updates(n)
        self.counters.deferred_updates -= done
        for r in self.counters.rows_owed:
            r["before"] = max(0, r["before"] - done)

    def _preempt(self) -> None:
        """Checkpoint (owing ``deferred_updates``), ``status: preempted``, and stop with :class:`Preempted`."""
        self.save_checkpoint()
        self._write_summary("preempted")
        raise Preempted(f"stopped by {_signal_name(self._signal)} at step {self.counters.step}; rerun the same "
                        "command to resume")

    def _raise_if_diverged(self) -> None:
        w = self.window
        if w.groups and not w.finite():
            self._raise_diverged(f"non-finite loss terms {w.nonfinite_terms()}")
        bad = self.agent.nonfinite_parameters()  # one sync per episode / log row; the env refuses NaN actions
        if bad:
            self._raise_diverged(f"non-finite weights {bad[:6]}{' ...' if len(bad) > 6 else ''}")

    def _raise_diverged(self, what: str) -> None:
        where = (f"the last checkpoint in {self.ckpt_dir} is from before the divergence"
                 if ckpt.has_state(self.ckpt_dir) else
                 "it diverged before its first checkpoint, so none was written")
        raise DivergenceError(
            f"{what} at step {self.counters.step} (grad step {self.agent.grad_steps}); "
            f"{where}. Lower the learning rates or check the inputs, then rerun with a new out=")

    def _log_or_owe_row(self, t_window: float, steps_window: int) -> None:
        """The train.csv row now, or, when a pre-emption put off some of its updates, owed: the resume writes it
        after them (``_settle_preemption``)."""
        c = self.counters
        if self._signal is not None and (c.deferred_updates or c.rows_owed):
            c.rows_owed.append({"step": c.step, "before": c.deferred_updates, "episode_return": self._episode_return(),
                                "steps_per_s": steps_window / max(t_window, 1e-9)})
        else:
            self._log_train(t_window, steps_window)

    def _episode_return(self) -> float | None:
        """The mean of the latest episode of each env (None until the first episode ends)."""
        return float(np.mean(self.recent_returns[-self.cfg.num_envs:])) if self.recent_returns else None

    def _log_train(self, t_window: float, steps_window: int, owed: dict | None = None):
        """A train.csv row of the loss terms since the last one; ``owed``: a row a pre-emption put off, written
        with the step, episode return and speed of when it was due."""
        self._raise_if_diverged()
        step = self.counters.step if owed is None else int(owed["step"])
        row = {"step": step, "grad_steps": self.agent.grad_steps, "wall_time": self._wall(),
               "steps_per_s": steps_window / max(t_window, 1e-9) if owed is None else owed["steps_per_s"]}
        # always a column (empty until the first episode ends)
        row["episode_return"] = self._episode_return() if owed is None else owed["episode_return"]
        row.update(self.window.means())  # one host sync per row
        self.window.clear()
        self.train_log.append(row)
        self.sinks.log({f"train/{k}": v for k, v in row.items() if k != "step" and v is not None}, step)

    def run(self) -> Path:
        """Train (or resume, or do nothing for a finished run); one process per run directory at a time."""
        import fcntl

        try:
            lock = open(self.run_dir / ".lock", "a+")  # run_dir exists since __init__
        except OSError as e:
            finished = self._finished_step()
            if finished is not None:   # a read-only copy of a finished run: nothing to write, nothing to do
                log.info("%s already finished at step %d; nothing to do", self.run_dir, finished)
                return self.run_dir
            raise ConfigError(f"cannot write in {self.run_dir} ({e.strerror or e}); {write_fix(e)}") from None
        with lock:
            try:  # released by the OS however this process ends (SIGKILL included): never stale
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                lock.seek(0)
                other = lock.read().strip() or "?"
                raise ConfigError(f"another process (pid {other}) is training in {self.run_dir}; wait for it to "
                                  "finish or stop it, or pass another out=") from None
            except OSError as e:  # a file system without flock (some NFS mounts): train, unguarded
                log.warning("cannot lock %s (%s): nothing stops a second trainer on this run folder",
                            self.run_dir, e)
            try:  # unbuffered: a failed write must not fail again when the file closes
                os.ftruncate(lock.fileno(), 0)
                os.pwrite(lock.fileno(), str(os.getpid()).encode(), 0)
            except OSError as e:  # the disk is full before anything ran
                raise ConfigError(f"cannot write in {self.run_dir} ({e.strerror or e}); {write_fix(e)}") from None
            return self._run()

    def _run(self) -> Path:
        from tqdm import tqdm

        cfg = self.cfg
        finished = self._finished_step()
        if finished is not None and self._new_config and ckpt.has_state(self.ckpt_dir):
            # config.yaml deleted from a finished run: "nothing to do" must not adopt another command's config
            self._check_checkpoint_config()
        if finished is not None:
            log.info("%s already finished at step %d; nothing to do", self.run_dir, finished)
            if self._loaded is None and ckpt.has_state(self.ckpt_dir):
                try:   # its results stand, but a broken checkpoint should be known before it is needed
                    ckpt.load_state(self.ckpt_dir)
                except ckpt.CheckpointError as e:
                    log.warning("%s; the run's results (eval.csv, summary.json) are intact, but it cannot be "
                                "extended, re-evaluated or loaded with load_agent", e)
            if not cfg.keep_replay or ckpt.replay_dropped(self.ckpt_dir) is not None:  # or finish a cut-short drop
                self._drop_replay(finished)
            return self.run_dir
        if self._new_config and ckpt.has_state(self.ckpt_dir):
            self._check_checkpoint_config()
        try:
            self._build()
        except (ValueError, FileNotFoundError) as e:  # bad media folder, impossible spec, ...: say what
            if self._new_config and not ckpt.has_state(self.ckpt_dir):
                # nothing ran: leave no config.yaml behind, or the corrected command would be refused as a
                # different configuration in this out=
                (self.run_dir / "config.yaml").unlink(missing_ok=True)
            raise ConfigError(str(e)) from e
        self.recent_returns: list[float] = []
        self.window = LossWindow()  # partial train.csv row (restored on resume)
        resumed = self._try_resume()
        self._last_ckpt_step = self.counters.step if resumed else None
        if not resumed and (self.eval_log.rows or self.train_log.rows):
            # an attempt killed before its first checkpoint: its rows would otherwise stay, doubled by this one
            log.warning("%s holds %d eval.csv / %d train.csv rows of an attempt stopped before its first checkpoint; "
                        "the run starts over and rewrites them", self.run_dir, self.eval_log.rows, self.train_log.rows)
            self.eval_log.truncate(0)
            self.train_log.truncate(0)
        # TensorBoard hides the events a killed attempt logged after the step this one continues from
        self.sinks = Sinks(self.run_dir, cfg, self.config_dict, purge_step=self.counters.step + 1 if resumed else 0)
        if not resumed:  # where to look (eval.csv, train.csv, tb/) while it runs, not only at the end
            from metricrl.envs.distractions import uses_offline_media

            media = ""
            if uses_offline_media(cfg.obs, cfg.distraction, cfg.media_dir, cfg.media_eval_dir):
                which = ("training and OOD" if not (cfg.media_dir or cfg.media_eval_dir)
                         else "OOD" if cfg.media_dir else "training")
                media = (f"; {which} backgrounds from the bundled offline media, not the paper's Kinetics clips: "
                         "media_dir= / media_eval_dir= choose yours")
            log.info("training %s on %s (%s, %s%s) for %d transitions in %s", cfg.agent["name"], cfg.task, cfg.obs,
                     cfg.distraction, media, cfg.steps, self.run_dir)
        self._write_summary("running")
        self._t0 = time.time()
        self._last_ckpt = time.time()
        self._install_signals()
        # not on a terminal (a sweep's run.log, a Slurm .out, nohup): tqdm would write its redraws with
        # carriage returns into the file (~700 B/s, 2 MB per state run); one log line per evaluation instead
        tty = _on_terminal()
        self._progress_lines = cfg.progress and not cfg.quiet and not tty
        self._step0, self._time0 = self.counters.step, time.time()
        bar = self._bar = tqdm(total=cfg.steps, initial=min(self.counters.step, cfg.steps), unit="step",
                               dynamic_ncols=True, disable=cfg.quiet or not cfg.progress or not tty,
                               desc=f"{cfg.agent['name']} {cfg.task}", smoothing=0.05)
        redirect = contextlib.ExitStack()
        if not bar.disable:  # log lines (checkpoints, Ctrl-C, warnings) above the bar, not glued to its line
            redirect.enter_context(_log_above_bar())
        c = self.counters
        try:
            if c.step == 0 and cfg.eval_at_start and c.eval_rows == 0:
                self.evaluate()
                c.next_eval = self.eval_every
            if resumed:
                self._settle_preemption()
            obs, info = self.env.reset()
            first = True
            ep_return = np.zeros(cfg.num_envs)
            log_every = resolved_log_every(cfg)
            next_log = (c.step // log_every + 1) * log_every
            t_window, steps_window = time.time(), 0
            while c.step < cfg.steps:
                if c.step < cfg.init_steps:
                    action = self.rng.uniform(-1.0, 1.0, size=(cfg.num_envs, self.env.action_dim)).astype(np.float32)
                else:
                    action = self.agent.act(obs, sample=True)
                    if not np.isfinite(action).all():  # weights overflowed under a finite loss: the env refuses NaN
                        self._raise_if_diverged()  # names the weights
                        self._raise_diverged("non-finite actions from the policy")
                next_obs, reward, terminated, truncated, info = self.env.step(action)
                self.buffer.add(obs, action, reward, next_obs, first=first)
                first = False
                ep_return += reward
                c.step += cfg.num_envs
                steps_window += cfg.num_envs
                bar.update(cfg.num_envs)
                n = self._updates_due()
                # pre-empted (a signal now or during a burst): finish the episode fast, owe the updates not done
                c.deferred_updates += n - self._updates(n)
                obs = next_obs
                ended = bool(np.any(truncated) or np.any(terminated))
                if ended:  # before the log row, so that a row at an episode's last step has its return
                    c.episodes += cfg.num_envs
                    self.recent_returns = (self.recent_returns + ep_return.tolist())[-100:]
                    ep_return[:] = 0
                if c.step >= next_log:
                    self._log_or_owe_row(time.time() - t_window, steps_window)
                    t_window, steps_window = time.time(), 0
                    next_log += log_every
                if not ended:
                    continue
                # ---- episode boundary: every env truncates together
                self._raise_if_diverged()  # before this boundary's checkpoint
                # pre-empted: no evaluation now (a pixel one takes a minute); the resume does it after the owed
                # updates (_settle_preemption)
                if self._signal is None and (c.step >= c.next_eval or c.step >= cfg.steps):
                    row = self.evaluate()
                    while c.next_eval <= c.step:
                        c.next_eval += self.eval_every
                    bar.set_postfix(ret_id=f"{row.get('return_id', float('nan')):.0f}",
                                    df_id=f"{row.get('df_id') if row.get('df_id') is not None else float('nan'):.3g}")
                    if self._progress_lines:
                        self._log_progress(row)
                if self._signal is not None:
                    self._preempt()
                if c.step >= cfg.steps:
                    break
                if time.time() - self._last_ckpt >= cfg.checkpoint_minutes * 60:
                    self.save_checkpoint()
                obs, info = self.env.reset()
                first = True
            if self.window.groups or c.deferred_updates:
                self._log_or_owe_row(time.time() - t_window, steps_window)
            if self._signal is not None:  # the budget ended mid-episode with a signal pending
                self._preempt()
            if c.last_eval_step != c.step:  # the budget ended mid-episode
                self.evaluate()
            self.save_checkpoint()
            self._write_summary("finished")
        except Preempted:
            raise
        except DivergenceError:
            self._write_summary("diverged")
            raise
        except KeyboardInterrupt:  # a second Ctrl-C: stopped at once, resumable from the last checkpoint
            self._write_summary("interrupted")
            raise
        except OSError as e:
            try:
                self._write_summary("failed")
            except OSError:
                pass  # not even the old summary.json could be overwritten (see _overwrite_in_place)
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                at = (f"the last complete checkpoint (step {self._last_ckpt_step}) is intact"
                      if self._last_ckpt_step is not None else "no checkpoint was written yet")
                raise DiskFullError(f"no space left for the run's files in {self.run_dir} ({e}) at step {c.step}; "
                                    f"{at}. Free space (or set out= on a bigger disk for new runs) and rerun the "
                                    "same command to resume") from e
            raise
        except BaseException:
            try:
                self._write_summary("failed")
            except OSError:
                pass  # e.g. a full disk: the error that brought us here is the one to show
            raise
        finally:
            bar.close()
            redirect.close()
            self._restore_signals()
            self.sinks.close()
            for env in (self.env, self.eval_id, self.eval_ood):
                if env is not None:
                    env.close()
        if not cfg.keep_replay:  # only here: a stopped, diverged or failed run keeps what a resume needs
            self._drop_replay(c.step)
        if resumed:
            log.info("run finished after resume: %s", self.run_dir)
        return self.run_dir

    def _finished_step(self) -> int | None:
        return finished_step(self.run_dir, self.cfg.steps)

    def _check_replay_kept(self) -> None:
        """A run whose replay buffer was dropped (keep_replay=false) cannot train on: refused before anything is
        built or rewritten (config.yaml included), since an empty buffer must not pass for the run's."""
        dropped = ckpt.replay_dropped(self.ckpt_dir)
        if dropped is None or self._finished_step() is not None:
            return
        at = f" at step {dropped['step']}" if "step" in dropped else ""
        raise ConfigError(
            f"the replay buffer of {self.run_dir} was dropped when the run finished{at} (keep_replay=false): it "
            f"cannot be extended to steps={self.cfg.steps}; start a new run (another out=, with keep_replay=true "
            "for a run you may want to extend)")

    def _drop_replay(self, step: int) -> None:
        """keep_replay=false: delete the finished run's replay files, its last checkpoint and summary being written."""
        had_prev = (self.ckpt_dir / ckpt.PREVIOUS).is_file()
        try:
            freed = ckpt.drop_replay(self.ckpt_dir, step)
        except OSError as e:  # the run's results are complete: say so, do not fail it
            log.warning("keep_replay=false: cannot delete the replay buffer in %s (%s); rerun the same command to "
                        "retry", self.ckpt_dir / ckpt.REPLAY, e)
            return
        if freed:
            log.info("keep_replay=false: deleted the finished run's replay buffer%s (%.1f MB freed)",
                     " and state.prev.pt" if had_prev else "", freed / 2**20)

    def _log_progress(self, row: dict) -> None:
        """The progress bar's content as one log line (stderr is not a terminal)."""
        c, total = self.counters, self.cfg.steps
        rate = (c.step - self._step0) / max(time.time() - self._time0, 1e-9)
        eta = (total - c.step) / rate if rate > 0 else float("nan")
        figs = " ".join(f"{k}={row[k]:.4g}" for k in ("return_id", "return_ood", "df_id", "df_ood")
                        if row.get(k) is not None and not (isinstance(row[k], float) and math.isnan(row[k])))
        log.info("step %d/%d (%.0f%%) %s %.0f steps/s, ETA %s", c.step, total, 100 * c.step / total, figs, rate,
                 time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) and eta < 86400
                 else (f"{eta / 86400:.1f} d" if math.isfinite(eta) else "?"))

    # ------------------------------------------------------------------ summary
    def _write_summary(self, status: str) -> None:
        write_summary(self.run_dir, self.cfg, status, self.counters.step,
                      getattr(getattr(self, "agent", None), "grad_steps", 0),
                      wall_time=self._wall() if hasattr(self, "_t0") else None,
                      checkpoint_step=getattr(self, "_last_ckpt_step", None))


@contextlib.contextmanager
def _log_above_bar():
    """tqdm's logging_redirect_tqdm, keeping the user's console logging as set: only when the root logger has a
    console handler (tqdm would add one, printing lines that went to a file only), and at that handler's level
    (tqdm's has none: a console at WARNING would print every INFO line)."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    console = [h for h in logging.root.handlers if isinstance(h, logging.StreamHandler)  # as tqdm tells them
               and getattr(h, "stream", None) in (sys.stdout, sys.stderr)]
    if not console:
        yield
        return
    with logging_redirect_tqdm():
        logging.root.handlers[-1].setLevel(console[0].level)  # tqdm's handler, put last in place of the console's
        yield


def _signal_name(signum: int) -> str:
    """'SIGINT (Ctrl-C)', 'SIGTERM', ...: what a user recognises, rather than 'signal 2'."""
    try:
        name = signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"
    return {"SIGINT": "SIGINT (Ctrl-C)", "SIGHUP": "SIGHUP (terminal closed)"}.get(name, name)


def train(cfg) -> Path:
    """Run (or resume) one experiment; returns its run directory. ``cfg``: a TrainConfig, a dict of overrides or
    a list of 'key=value' strings (:func:`metricrl.training.config.as_config`: checked before anything runs)."""
    return Trainer(as_config(cfg)).run()
