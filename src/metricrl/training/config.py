"""The run configuration: one flat, typed schema; `key=value` overrides always win over presets.

`agent=<preset>` picks a method preset (metricrl.agents); `agent.<field>=<value>` overrides one of its
fields. Everything else is a top-level key of `TrainConfig`. Unknown keys and bad values fail before any
environment is built, with a message naming the key and the valid choices.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from metricrl import yamlio

OBS_TYPES = ("state", "pixels")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("fp32", "bf16")
#: what an unset ``distraction`` means: the paper's headline setting of each observation type
DEFAULT_DISTRACTION = {"state": "gaussian", "pixels": "video"}

# Keys that may differ between the original command and a resume of the same run directory.
RUNTIME_KEYS = frozenset(
    {"steps", "out", "device", "threads", "quiet", "tensorboard", "wandb", "wandb_project",
     "checkpoint_minutes", "keep_replay", "log_every", "progress", "flush_denormal", "precision"}
)


@dataclass
class TrainConfig:
    """Every setting of one training run (defaults: the paper's protocol, reference-facts §2, §8)."""

    agent: dict = field(default_factory=lambda: {"name": "sac"})
    task: str = "cheetah/run"
    obs: str = "state"
    distraction: str | None = None  # None: DEFAULT_DISTRACTION of the obs type (gaussian / video)
    # environment settings (metricrl.envs)
    noise_dim: int = 32
    noise_std: float = 1.0
    noise_mean: float = 0.0
    proj_std: float = 1.0
    media_dir: str | None = None
    media_eval_dir: str | None = None
    num_frames: int = 1000
    pixel_noise_std: float = 1.0
    action_repeat: int | None = None  # None: the paper's per-task table (decisions #2)
    render_quality: str = "fast"
    max_episode_steps: int | None = None  # agent steps; None: 1000 control steps (tests/demos only)
    # protocol
    seed: int = 1
    steps: int = 2_500_000  # agent transitions summed over parallel envs (decisions #1)
    num_envs: int = 10
    replay_capacity: int | None = None   # null: DEFAULT_REPLAY_CAPACITY, capped at the budget
    batch_size: int = 128
    init_steps: int = 1000  # random warm-up transitions
    init_updates: int = 1000  # one burst of updates after the warm-up (decisions #16)
    replay_ratio: float = 0.2  # gradient updates per transition
    eval_every: int | None = None  # transitions; None: every 50 training episodes (the reference)
    eval_episodes: int = 10  # one episode per parallel eval env
    eval_at_start: bool = False
    df: bool = True  # compute the denoising factor where the setting has a distraction
    df_k: int = 16  # positives and negatives per anchor
    df_max_anchors: int | None = None  # None: every eval observation is an anchor (the paper)
    window: list | None = None  # reporting window [lo, hi]; None: paper's or the last 5% of the budget
    # runtime
    out: str | None = None
    device: str = "auto"
    threads: int = 0  # 0: auto
    # FTZ/DAZ: Adam's first moment of ReLU weights that see zero gradients decays into the float32 denormal
    # range after ~800 updates, which makes the CPU Adam step ~8x slower; flushing changes only values < 1.2e-38
    flush_denormal: bool = True
    # pixel encoder compute precision: bf16 = convolutions + fc in bfloat16 on float32 parameters and optimizer
    # state (mixed precision, ~2.4x faster pixel updates on CPUs with AMX; experimental: it learned slower in a
    # 3-seed check, docs/agents.md "Precision"); fp32 = the reference's numerics
    precision: str = "fp32"
    checkpoint_minutes: float = 30.0
    # false: a finished run deletes its replay buffer's files (~20 GiB for a pixel run): evaluate / load_agent still
    # work, extending the run (a larger `steps`) does not
    keep_replay: bool = True
    log_every: int | None = None  # transitions between train.csv rows; null: steps / 10, at most 5,000
    quiet: bool = False
    progress: bool = True
    tensorboard: bool = False
    wandb: bool = False
    wandb_project: str = "metricrl"


#: one line per key for `metricrl config` / `metricrl train --help` (docs/training.md has the details)
KEY_HELP = {
    "agent": "method preset (`metricrl presets`); agent.<field>=<value> overrides a field",
    "task": "domain/task (`metricrl tasks`)",
    "obs": "state | pixels",
    "distraction": "null: gaussian with obs=state, video with obs=pixels (docs/envs.md lists all)",
    "noise_dim": "state: distracting noise dimensions m",
    "noise_std": "state: std sigma of the noise dimensions",
    "noise_mean": "state: mean mu of the noise dimensions",
    "proj_std": "state: std of the random projection's entries (random_projection)",
    "media_dir": "pixels: training clips / images; null: the offline default",
    "media_eval_dir": "pixels: held-out clips / images of the OOD eval env; null: the offline default",
    "num_frames": "pixels: frames per video bank",
    "pixel_noise_std": "pixels: std of the per-pixel Gaussian noise (distraction=noise)",
    "action_repeat": "null: the paper's per-task value (`metricrl tasks`)",
    "render_quality": "pixels: fast (no MSAA / shadows / reflections) | standard (dm_control's render)",
    "max_episode_steps": "agent steps per episode; null: 1000 control steps (for tests and demos)",
    "seed": "training env i uses seed + i; eval envs, projection A and media derive from it",
    "steps": "budget: transitions summed over the parallel envs (x action repeat = frames)",
    "num_envs": "parallel training envs",
    "replay_capacity": "transitions kept (null: 1,000,000 capped at steps; a typed value is kept as typed, e.g. for "
                       "a pilot you will extend)",
    "batch_size": "transitions per gradient update",
    "init_steps": "uniform random warm-up transitions",
    "init_updates": "burst of gradient updates right after the warm-up",
    "replay_ratio": "gradient updates per transition after the burst",
    "eval_every": "transitions between evaluations; null: every 50 training episodes",
    "eval_episodes": "deterministic eval episodes, one per parallel eval env",
    "eval_at_start": "also evaluate the untrained agent at step 0",
    "df": "compute the denoising factor at each evaluation",
    "df_k": "positives and negatives per anchor of the DF",
    "df_max_anchors": "DF on a random subset of this many anchors; null: every eval observation",
    "window": "summary.json averages the evals in [lo, hi]; null: [1.95M, 2.05M], a short run's last 5 %",
    "out": "run folder; null: runs/<domain>-<task>/<obs>-<distraction>/<agent>/seed_<n>-<hash>",
    "device": "auto | cpu | cuda | cuda:<i> (auto: CUDA when present)",
    "threads": "torch threads; 0: at most 2",
    "flush_denormal": "flush float32 denormals to zero (else CPU Adam slows ~8x after ~800 updates)",
    "precision": "pixels: fp32 | bf16 (experimental bfloat16 pixel encoder)",
    "checkpoint_minutes": "minutes between checkpoints (0: every episode boundary), plus one at the end",
    "keep_replay": "keep checkpoint/replay/ once the run finished; false: delete it then (the run cannot be extended)",
    "log_every": "transitions between train.csv rows (null: steps / 10, at most 5,000)",
    "quiet": "no progress bar, warnings only",
    "progress": "show the progress bar (quiet=true hides it too)",
    "tensorboard": "also write TensorBoard events to <out>/tb",
    "wandb": "also log to Weights & Biases (offline unless WANDB_MODE says otherwise)",
    "wandb_project": "the W&B project",
}


def cli_text(value: Any) -> str:
    """A value as it is typed on the command line (`null`, `true`, `[1, 2]`), so a shown default can be pasted."""
    if isinstance(value, dict) and "name" in value:  # the agent: its preset
        return str(value["name"])
    return yaml.safe_dump(value, default_flow_style=True, width=1 << 16).strip().removesuffix("...").strip()


def describe_keys() -> list[tuple[str, str, str]]:
    """(key, default as typed on the command line, meaning) of every TrainConfig key, in schema order."""
    defaults = TrainConfig()
    return [(f.name, cli_text(getattr(defaults, f.name)), KEY_HELP.get(f.name, "")) for f in fields(TrainConfig)]


class ConfigError(ValueError):
    """A bad key or value in the run configuration."""


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _field_names() -> list[str]:
    return [f.name for f in fields(TrainConfig)]


def _suggest(name: str, choices) -> str:
    by_lower = {str(c).lower(): str(c) for c in choices}  # agent=SAC, obs=Pixels: a matter of case
    close = difflib.get_close_matches(str(name).lower(), list(by_lower), n=3)
    return f" Did you mean {', '.join(by_lower[c] for c in close)}?" if close else ""


def _parse_value(text: str) -> Any:
    """YAML scalars: `8` -> int, `0.2` -> float, `true` -> bool, `null` -> None, `[1,2]` -> list."""
    try:
        return yamlio.load(text) if text != "" else ""
    except yaml.YAMLError:
        return text


#: top-level keys whose values are text (names, folders): never read as YAML numbers, booleans or lists
_TEXT_KEYS = frozenset(f.name for f in fields(TrainConfig) if str(f.type).startswith("str"))
_NULL_TEXT = frozenset({"null", "Null", "NULL", "None"})


def parse_overrides(args: list[str]) -> dict[str, Any]:
    """`["agent=dbc", "agent.lambda_M=0.3", "seed=2"]` -> nested dict of overrides."""
    if isinstance(args, (str, bytes)) or not isinstance(args, (list, tuple)):  # a str was read letter by letter
        raise TypeError(f"parse_overrides takes a list of 'key=value' strings, e.g. parse_overrides(['agent=sac', "
                        f"'steps=3000']), got {type(args).__name__}")
    out: dict[str, Any] = {}
    given: dict[str, str] = {}
    for arg in args:
        if "=" not in arg:
            raise ConfigError(f"expected key=value, got {arg!r} (e.g. task=cheetah/run)")
        key, _, text = arg.partition("=")
        key = key.strip().lstrip("+")
        # text keys take the text as typed: YAML would make out=0123 the folder 83, out=yes 'True', 12:30 '750'
        value = text if key in _TEXT_KEYS and text not in _NULL_TEXT else _parse_value(text)
        if key in given and given[key] != text:  # out=A ... out=B: say which one is used
            import logging

            logging.getLogger("metricrl").warning("%s is given twice (%s=%s, then %s=%s): the last one is used",
                                                  key, key, given[key], key, text)
        given[key] = text
        if key in ("agent", "agent.name"):
            out.setdefault("agent", {})["name"] = text   # a preset name as typed (agent.name=[1] raised TypeError)
        elif key.startswith("agent."):
            out.setdefault("agent", {})[key[len("agent."):]] = value
        else:
            out[key] = value
    return out


def _coerce(name: str, value: Any) -> Any:
    default = getattr(TrainConfig(), name)
    ftype = {f.name: f.type for f in fields(TrainConfig)}[name]
    nullable = "None" in str(ftype)
    if value == "None" and nullable:  # Python's spelling of null, as a researcher types it
        value = None
    if value is None:
        if nullable:
            return None
        raise ConfigError(f"{name} may not be null (default {default!r})")
    or_null = " or null" if nullable else ""
    if isinstance(default, bool) or ftype == "bool":
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name} must be true or false, got {value!r}")
    if ftype.startswith("int"):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer{or_null}, got {value!r}")
        return value
    if ftype.startswith("float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} must be a number{or_null}, got {value!r}")
        return float(value)
    if ftype.startswith("list"):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list like [lo,hi]{or_null}, got {value!r}")
        return list(value)
    if ftype.startswith("str"):
        if isinstance(value, (bool, list, tuple, dict)):  # from a sweep file: `out: yes` is True, not a folder
            raise ConfigError(f"{name} must be text{or_null}, got {value!r} (quote it in a YAML file)")
        return str(value)
    return value


def as_config(cfg: Any) -> TrainConfig:
    """What :func:`metricrl.training.train` accepts, as a checked TrainConfig: a TrainConfig (checked again, so
    that one made by hand or edited after build_config cannot skip validation), a dict of overrides, or a list of
    'key=value' strings."""
    if isinstance(cfg, TrainConfig):
        return build_config(None, base=cfg)
    if isinstance(cfg, dict):
        return build_config(cfg)
    if isinstance(cfg, (list, tuple)):
        return build_config(parse_overrides(cfg))
    raise TypeError(f"train takes a TrainConfig (build_config(...)), a dict of overrides or a list of 'key=value' "
                    f"strings, got {type(cfg).__name__}")


def build_config(overrides: dict[str, Any] | None = None, base: TrainConfig | None = None) -> TrainConfig:
    """Apply overrides (as from `parse_overrides`) to the defaults and validate everything."""
    if overrides is not None and not isinstance(overrides, dict):
        raise TypeError(f"build_config takes a dict of overrides, e.g. build_config(parse_overrides(['agent=sac', "
                        f"'steps=3000'])), got {type(overrides).__name__}")
    cfg = dataclasses.replace(base) if base is not None else TrainConfig()
    cfg.agent = {"name": cfg.agent} if isinstance(cfg.agent, str) else dict(cfg.agent)
    names = _field_names()
    for key, value in (overrides or {}).items():
        if key == "agent":
            if isinstance(value, str):
                value = {"name": value}
            if not isinstance(value, dict):   # e.g. a MethodSpec: the config names a registered preset
                raise ConfigError(f"agent= takes a preset name or a dict {{'name': <preset>, <field>: value}}, got "
                                  f"{type(value).__name__}; for a MethodSpec of your own, register_preset(spec) and "
                                  "pass agent=spec.name")
            if "name" in value and value["name"] != cfg.agent.get("name"):
                cfg.agent = {"name": value["name"]}
            cfg.agent.update(value)
            continue
        if key not in names:
            raise ConfigError(f"unknown config key {key!r}.{_suggest(key, names)} "
                              f"Valid keys: {', '.join(names)} (and agent.<field>)")
        setattr(cfg, key, _coerce(key, value))
    if cfg.distraction is None:
        cfg.distraction = DEFAULT_DISTRACTION.get(cfg.obs)
    validate(cfg)
    return cfg


DEFAULT_REPLAY_CAPACITY = 1_000_000   # the paper's (decisions #1)


def replay_capacity(cfg: TrainConfig) -> int:
    """The replay buffer a new run allocates (a resumed run keeps its buffer's): ``replay_capacity`` as typed, or
    for null the paper's 1M no larger than the budget (a short run does not allocate, or checkpoint, a 1M
    buffer). A pilot meant to be extended passes its final capacity: the cap would keep the pilot's."""
    if cfg.replay_capacity is not None:
        return int(cfg.replay_capacity)
    return min(DEFAULT_REPLAY_CAPACITY, max(cfg.steps, cfg.batch_size, cfg.num_envs))


def resolve_agent_spec(cfg: TrainConfig):
    """The MethodSpec of this run: the named preset with the `agent.*` overrides applied."""
    from metricrl.agents import get_preset

    agent = dict(cfg.agent)
    name = agent.pop("name", None)
    if not name:
        raise ConfigError("agent is missing: pass agent=<preset> (see `metricrl presets`)")
    if not isinstance(name, str):
        raise ConfigError(f"agent must be a preset name (text), got {name!r} (see `metricrl presets`)")
    try:
        spec = get_preset(name)
    except (KeyError, ValueError) as e:
        from metricrl.agents import list_presets

        # say it once; none for a known name (a broken METRICRL_PLUGINS file: its error says what to fix)
        hint = "" if "did you mean" in str(e).lower() or name in list_presets() else _suggest(name, list_presets())
        raise ConfigError(f"agent={name!r}:{hint} {e}") from None
    if agent:
        types = {f.name: str(f.type) for f in fields(spec)}
        # agent.hidden_dim=None: Python's spelling of null, as for the top-level keys (_coerce)
        agent = {k: None if v == "None" and "None" in types.get(k, "") else v for k, v in agent.items()}
        known = list(types)
        hint = "".join(_suggest(k, known) for k in agent if k not in known)  # agent.lamda_M: did you mean ...
        try:
            spec = spec.replace(**agent)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"agent.{', agent.'.join(agent)}:{hint} {e}") from None
    return spec


MAX_SEED = 2 ** 31 - 1
MAX_THREADS = 1024
MAX_DF_K = 10_000
MAX_ENVS = 1024


def validate(cfg: TrainConfig) -> None:
    """Cheap checks of every value; raises ConfigError naming the key and its valid choices."""
    from metricrl.envs import get_task

    if cfg.obs not in OBS_TYPES:
        raise ConfigError(f"obs={cfg.obs!r} is not valid; choose one of {', '.join(OBS_TYPES)}."
                          f"{_suggest(cfg.obs, OBS_TYPES)}")
    if cfg.device not in DEVICES and not re.fullmatch(r"cuda:\d+", cfg.device):  # cuda: / cuda:x: torch fails later
        raise ConfigError(f"device={cfg.device!r} is not valid; choose one of {', '.join(DEVICES)}, cuda:<i>")
    if cfg.precision not in PRECISIONS:
        raise ConfigError(f"precision={cfg.precision!r} is not valid; choose one of {', '.join(PRECISIONS)}")
    if cfg.precision != "fp32" and cfg.obs != "pixels":
        raise ConfigError(f"precision={cfg.precision} applies to the pixel encoder only; use precision=fp32 "
                          "with obs=state")
    if cfg.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"device={cfg.device} but no CUDA device is available; use device=cpu or auto")
        index = int(cfg.device.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            n = torch.cuda.device_count()
            raise ConfigError(f"device={cfg.device} but this machine has {n} CUDA device{'s' if n != 1 else ''} "
                              f"(cuda:0{f' to cuda:{n - 1}' if n > 1 else ''}); pass one of them, or device=cuda")
    try:
        get_task(cfg.task)
    except (KeyError, ValueError) as e:
        raise ConfigError(f"task: {e}") from None
    _validate_distraction(cfg)
    positive = ["steps", "num_envs", "replay_capacity", "batch_size", "eval_episodes", "df_k", "num_frames",
                "log_every"]
    for key in positive:
        if getattr(cfg, key) is not None and getattr(cfg, key) <= 0:  # log_every: null until resolved
            raise ConfigError(f"{key} must be positive, got {getattr(cfg, key)}")
    for key in ("init_steps", "init_updates", "threads", "noise_dim", "seed"):
        if getattr(cfg, key) < 0:
            raise ConfigError(f"{key} must be >= 0, got {getattr(cfg, key)}")
    if cfg.df and cfg.max_episode_steps is not None and 0 < cfg.eval_episodes * cfg.max_episode_steps < 2:
        raise ConfigError(f"df=true with eval_episodes={cfg.eval_episodes} x max_episode_steps="
                          f"{cfg.max_episode_steps}: the DF needs at least 2 eval observations (its negatives are the "
                          "rollout's other observations); pass df=false or more steps / episodes")
    for key in ("num_envs", "eval_episodes"):   # one env each: eval_episodes=1e12 built envs until memory ran out
        if getattr(cfg, key) > MAX_ENVS:
            raise ConfigError(f"{key}={getattr(cfg, key)} is more than {MAX_ENVS} (one environment each; the paper "
                              f"uses 10); pass at most {MAX_ENVS}")
    if cfg.df_k > MAX_DF_K:  # per anchor: df_k emitted positives at once, and an (anchors, df_k) index array
        raise ConfigError(f"df_k={cfg.df_k} is more than {MAX_DF_K:,} positives and negatives per anchor (the paper "
                          "uses 16): the DF's per-anchor arrays would outgrow memory at the first evaluation; "
                          f"pass df_k=16, or at most {MAX_DF_K:,}")
    if cfg.threads > MAX_THREADS:  # checked here without the machine's core count: a sweep checks on a login node
        raise ConfigError(f"threads={cfg.threads} is more than {MAX_THREADS}: torch cannot start that many (BLAS "
                          "crashes); pass threads=0 (auto) or at most the machine's core count")
    if cfg.seed > MAX_SEED:  # torch and the env seeds (seed + offsets) overflow a 64-bit integer further up
        raise ConfigError(f"seed must be at most {MAX_SEED:,} (2**31 - 1), got {cfg.seed}")
    if not (math.isfinite(cfg.replay_ratio) and cfg.replay_ratio >= 0):  # inf / nan failed at the first update
        raise ConfigError(f"replay_ratio must be a finite number >= 0, got {cfg.replay_ratio}")
    if not cfg.checkpoint_minutes >= 0:  # nan (never a checkpoint) too; inf: only the final one
        raise ConfigError(f"checkpoint_minutes must be >= 0 (0: at every episode boundary), got {cfg.checkpoint_minutes}")
    if cfg.df_max_anchors is not None and cfg.df_max_anchors < 1:  # else the first evaluation fails, mid-run
        raise ConfigError(f"df_max_anchors must be >= 1 or null (null: every eval observation), got {cfg.df_max_anchors}")
    if cfg.max_episode_steps is not None and cfg.max_episode_steps <= 0:
        raise ConfigError(f"max_episode_steps must be positive or null, got {cfg.max_episode_steps}")
    if cfg.out is not None and Path(str(cfg.out)).expanduser().is_file():
        raise ConfigError(f"out={cfg.out!r} is a file, not a run folder; choose another out")
    if cfg.replay_capacity is not None and cfg.batch_size > cfg.replay_capacity:
        raise ConfigError(f"batch_size={cfg.batch_size} is larger than replay_capacity={cfg.replay_capacity}; "
                          "lower batch_size or raise replay_capacity")
    if replay_capacity(cfg) < cfg.num_envs:   # each vector step writes num_envs slots of the ring at once
        raise ConfigError(f"num_envs={cfg.num_envs} is larger than replay_capacity={replay_capacity(cfg)}: one "
                          "vector step stores num_envs transitions at once; lower num_envs or raise replay_capacity")
    if cfg.init_steps < cfg.batch_size and cfg.init_steps < cfg.steps:
        raise ConfigError(f"init_steps={cfg.init_steps} must be at least batch_size={cfg.batch_size} "
                          "so that the first update has a full batch")
    if cfg.eval_every is not None and cfg.eval_every <= 0:
        raise ConfigError(f"eval_every must be positive or null, got {cfg.eval_every}")
    if cfg.window is not None and (len(cfg.window) != 2 or not all(_is_number(x) for x in cfg.window)
                                   or cfg.window[0] > cfg.window[1]):
        raise ConfigError(f"window must be [lo, hi], two numbers (transitions) with lo <= hi, got {cfg.window}")
    if cfg.action_repeat is not None and cfg.action_repeat <= 0:
        raise ConfigError(f"action_repeat must be positive, got {cfg.action_repeat}")
    if cfg.action_repeat is not None and cfg.action_repeat > 1000 and cfg.max_episode_steps is None:
        raise ConfigError(f"action_repeat={cfg.action_repeat} is longer than an episode (1000 control steps): each "
                          "episode would be one action that overruns the time limit; pass an action_repeat of at "
                          "most 1000 (the paper's: 2, 4 or 8), or max_episode_steps= with it")
    if cfg.window is not None and cfg.window[0] < 0:
        raise ConfigError(f"window=[{cfg.window[0]}, {cfg.window[1]}] starts below 0: it counts transitions from the "
                          "start of the run; pass window=[lo, hi] with 0 <= lo <= hi")
    from metricrl.envs.dmc import resolve_settings

    try:  # the env's own checks (noise / projection ranges, ...): sweeps validate here, before any env exists
        resolve_settings(cfg.obs, cfg.distraction, env_settings(cfg))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    # the other obs type's values too: unused here (warned about), but render_quality=best must not pass
    other = ({"num_frames": cfg.num_frames, "pixel_noise_std": cfg.pixel_noise_std,
              "render_quality": cfg.render_quality} if cfg.obs == "state" else
             {"noise_dim": cfg.noise_dim, "noise_std": cfg.noise_std, "noise_mean": cfg.noise_mean,
              "proj_std": cfg.proj_std})
    try:
        resolve_settings("pixels" if cfg.obs == "state" else "state", "none", other)
    except ValueError as e:
        raise ConfigError(f"{e} (a {'pixel' if cfg.obs == 'state' else 'state'} setting, unused with "
                          f"obs={cfg.obs}, but not a valid value)") from None
    for key in ("media_dir", "media_eval_dir"):
        path = getattr(cfg, key)
        p = Path(os.path.expanduser(path)) if path is not None else None
        if cfg.obs == "pixels" and p is not None and not p.is_dir():
            what = (f"is a file, not a folder (its folder: {str(p.parent)!r})" if p.exists()
                    else "does not exist" + (f" (nor does its parent {str(p.parent)!r})" if not p.parent.is_dir()
                                             else ""))
            raise ConfigError(f"{key}={path!r} {what}; pass a folder of clips or images "
                              f"(mp4/avi/webm/jpg/png), or leave it unset for the offline default")
    _check_media_content(cfg)
    spec = resolve_agent_spec(cfg)  # validates the preset name and the agent.* fields
    if spec.has_metric and cfg.batch_size < 2:
        raise ConfigError(f"batch_size={cfg.batch_size}: agent={spec.name}'s metric loss compares pairs of the batch's "
                          "samples, and a batch of one pairs its sample with itself (a zero target: nothing to "
                          "learn); use batch_size >= 2 (the paper: 128)")


def resolved_log_every(cfg: TrainConfig):
    """``log_every``, its default (null) resolved: steps / 10, at most 5,000 (a quick try gets ~10 train.csv
    rows, a full run 500)."""
    if cfg.log_every is None and _is_number(cfg.steps):
        return int(min(5000, max(1, cfg.steps // 10)))
    return cfg.log_every


def _check_media_content(cfg: TrainConfig) -> None:
    """Pixel image / video backgrounds from media folders: one background of each split is built from them (one
    image, or the first frame of a clip), so that a folder without usable media of the run's kind (empty, only
    images for a video run, no clip whose first frame decodes) is refused here, and in a sweep's pre-check, not
    by every launched run. Clips that fail later in the file are found (and skipped) when a run builds its frame
    bank; decoding every clip of a large folder here would cost each sweep minutes."""
    import numpy as np

    from metricrl.envs import distractions as D
    from metricrl.envs import media
    from metricrl.envs.dmc import IMAGE_SIZE

    if cfg.obs != "pixels" or not (cfg.media_dir or cfg.media_eval_dir) or cfg.distraction in ("none", "noise"):
        return
    try:  # its message names both folders: no one setting's prefix (it named media_dir for a changed eval dir)
        media.check_disjoint(cfg.media_dir, cfg.media_eval_dir)
    except ValueError as e:
        raise ConfigError(f"distraction={cfg.distraction} backgrounds: {e}") from None
    for key, split in (("media_dir", "train"), ("media_eval_dir", "eval")):
        if getattr(cfg, key) is None:
            continue  # the bundled offline media
        try:
            D.make_background(cfg.distraction, split, np.random.default_rng(0), cfg.media_dir, cfg.media_eval_dir,
                              num_frames=1, size=IMAGE_SIZE)
        except ValueError as e:  # MediaError: nothing usable, the two folders overlap, ...
            named = f"{key}={getattr(cfg, key)!r}" in str(e)  # the media messages name the folder's setting
            msg = str(e) if named else f"{key}={getattr(cfg, key)!r}: {e}"
            raise ConfigError(f"distraction={cfg.distraction} backgrounds: {msg}") from None


def _validate_distraction(cfg: TrainConfig) -> None:
    from metricrl import envs

    valid = getattr(envs, "STATE_DISTRACTIONS" if cfg.obs == "state" else "PIXEL_DISTRACTIONS", None)
    if valid is not None and cfg.distraction not in valid:
        other = getattr(envs, "PIXEL_DISTRACTIONS" if cfg.obs == "state" else "STATE_DISTRACTIONS", ())
        hint = f" ({cfg.distraction!r} is a {'pixel' if cfg.obs == 'state' else 'state'} setting)" \
            if cfg.distraction in other else ""
        raise ConfigError(f"distraction={cfg.distraction!r} is not valid for obs={cfg.obs}{hint}; "
                          f"choose one of {', '.join(valid)}.{_suggest(cfg.distraction, valid)}")


STATE_ONLY_KEYS = ("noise_dim", "noise_std", "noise_mean", "proj_std")
PIXEL_ONLY_KEYS = ("media_dir", "media_eval_dir", "num_frames", "pixel_noise_std", "render_quality")


def inert_env_settings(cfg: TrainConfig) -> list[str]:
    """Env settings changed from their defaults that this run's obs type does not use (a state run given a
    media_dir, e.g. by a sweep-wide override that also reaches the pixel runs): warned about, not refused."""
    keys = PIXEL_ONLY_KEYS if cfg.obs == "state" else STATE_ONLY_KEYS
    defaults = TrainConfig()
    return [k for k in keys if getattr(cfg, k) != getattr(defaults, k)]


def distraction_uses(distraction: str) -> dict[str, bool]:
    """Whether each env setting shapes the observations under ``distraction`` (of its own obs type)."""
    d = str(distraction)
    return {"pixel_noise_std": d == "noise", "num_frames": d.startswith("video"),
            "media_dir": d.startswith(("images", "video")), "media_eval_dir": d.startswith(("images", "video")),
            "proj_std": d == "random_projection", "noise_dim": d != "none", "noise_std": d != "none",
            "noise_mean": d != "none"}


def idle_distraction_settings(cfg: TrainConfig) -> list[str]:
    """Settings of this run's obs type changed from their defaults that its distraction does not use
    (noise_dim with distraction=none, num_frames with images, ...): warned about, as inert_env_settings."""
    keys = STATE_ONLY_KEYS if cfg.obs == "state" else PIXEL_ONLY_KEYS
    uses, defaults = distraction_uses(cfg.distraction), TrainConfig()
    return [k for k in keys if k in uses and not uses[k] and getattr(cfg, k) != getattr(defaults, k)]


def env_settings(cfg: TrainConfig) -> dict[str, Any]:
    """The keyword settings passed to metricrl.envs.make_vector for this run (those of its obs type)."""
    from metricrl.envs import get_task

    if cfg.obs == "state":
        settings = dict(noise_dim=cfg.noise_dim, noise_std=cfg.noise_std, noise_mean=cfg.noise_mean,
                        proj_std=cfg.proj_std, projection_seed=cfg.seed)
    else:
        settings = dict(media_dir=cfg.media_dir, media_eval_dir=cfg.media_eval_dir, num_frames=cfg.num_frames,
                        pixel_noise_std=cfg.pixel_noise_std, render_quality=cfg.render_quality,
                        media_seed=cfg.seed)
    ar = cfg.action_repeat or get_task(cfg.task).action_repeat
    if cfg.action_repeat is not None:
        settings["action_repeat"] = cfg.action_repeat
    if cfg.max_episode_steps is not None:
        settings["time_limit"] = cfg.max_episode_steps * ar  # control steps
    return settings


def to_dict(cfg: TrainConfig, spec=None) -> dict[str, Any]:
    """The config as plain data; with `spec`, `agent` holds the preset name and every resolved spec field."""
    d = dataclasses.asdict(cfg)
    if spec is not None:
        fields_ = {k: v for k, v in dataclasses.asdict(spec).items() if k != "name"}
        d["agent"] = {"name": cfg.agent["name"], **fields_}
    return d


def save_yaml(d: dict, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(yaml.safe_dump(d, sort_keys=False))
    os.replace(tmp, path)


def load_yaml(path: Path) -> dict:
    return yamlio.load(Path(path).read_text())


def load_run_config(path: Path) -> dict:
    """A run folder's config.yaml, or ConfigError saying what is wrong with it and how to recover."""
    try:
        d = load_yaml(path)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(f"{path} cannot be read ({why}): restore it from a copy, or delete it and rerun the "
                          "run's original train command (which writes it anew and resumes from the "
                          "checkpoint, refusing a checkpoint of another method)") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{path} does not hold a run configuration (got {type(d).__name__}): restore it from a "
                          "copy, or delete it and rerun the run's original train command")
    return d


def run_locked(run_dir: str | Path) -> bool:
    """A trainer holds the run folder's ``.lock`` right now (its ``flock(LOCK_EX)`` excludes our shared probe).
    False without a lock file, or on a file system without flock (cannot tell)."""
    import fcntl

    try:
        with open(Path(run_dir) / ".lock") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            except OSError:
                return False
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    except OSError:
        return False
    return False


MEDIA_KEYS = ("media_dir", "media_eval_dir")


def recorded_media(run_dir: str | Path) -> dict[str, str]:
    """The absolute media folders the trainer recorded in the run's resolved.yaml ({} for a run from before that
    record, or one that never started)."""
    try:
        resolved = load_run_config(Path(run_dir) / "resolved.yaml")
    except ConfigError:
        return {}
    return {k: str(resolved[k]) for k in MEDIA_KEYS if resolved.get(k)}


def media_abspaths(cfg: TrainConfig) -> dict[str, str]:
    """The media folders as absolute paths (recorded in resolved.yaml: config.yaml keeps them as typed, and a
    relative one names another folder when a resume or an evaluation runs from elsewhere)."""
    return {k: os.path.abspath(os.path.expanduser(str(getattr(cfg, k)))) for k in MEDIA_KEYS if getattr(cfg, k)}


def last_step(steps: int, num_envs: int) -> int:
    """The step a budget ends at: whole vector steps, so ``steps`` rounded up to a multiple of ``num_envs``."""
    return -(-int(steps) // int(num_envs)) * int(num_envs)


def default_window(steps: float, num_envs: int = 1) -> tuple[float, float]:
    """The reporting window without ``window=``: the paper's [1.95M, 2.05M] when the budget reaches it, else the
    last 5% of the budget, up to the run's last step (steps=1000 on 3 envs ends, and is evaluated, at 1002)."""
    from metricrl.experiments.paper_numbers import REPORT_WINDOW

    if steps >= REPORT_WINDOW[1]:
        return float(REPORT_WINDOW[0]), float(REPORT_WINDOW[1])
    return 0.95 * steps, float(last_step(steps, num_envs))


def _canonical(v: Any) -> Any:
    """1.0 and 1 (and 1e0) are one value in a folder's hash."""
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if isinstance(v, (list, tuple)):
        return [_canonical(x) for x in v]
    return v


def _agent_for_hash(cfg: TrainConfig) -> dict:
    """The preset's name and the fields an ``agent.*`` override changed from the preset's values: an override
    that restates a preset value (``agent.feature_dim=50``) or prose (``agent.description``) is the same run."""
    from metricrl.agents import get_preset

    name = cfg.agent.get("name")
    try:
        now, base = resolve_agent_spec(cfg).to_dict(), get_preset(name).to_dict()
    except (ConfigError, KeyError, ValueError, TypeError):
        return dict(cfg.agent)   # refused later, with the reason
    out = {"name": name}
    out.update({k: _canonical(v) for k, v in now.items()
                if k not in ("name", "description") and k in cfg.agent and _canonical(v) != _canonical(base.get(k))})
    return out


def _out_path(cfg: TrainConfig, agent: dict) -> Path:
    d = dataclasses.asdict(cfg)
    for k in RUNTIME_KEYS | {"seed", "task", "obs", "distraction"}:
        d.pop(k, None)
    if d.get("replay_capacity") is None:   # the null default hashes as the 1M it was before: same folders
        d["replay_capacity"] = DEFAULT_REPLAY_CAPACITY
    d["agent"] = agent
    digest = hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:8]
    task = cfg.task.replace("/", "-")
    return Path("runs") / task / f"{cfg.obs}-{cfg.distraction}" / cfg.agent["name"] / f"seed_{cfg.seed}-{digest}"


def default_out(cfg: TrainConfig) -> str:
    """runs/<task>/<obs>-<distraction>/<agent>/seed_<n>-<hash of the other settings>; the agent's part of the hash
    is what its overrides change (:func:`_agent_for_hash`)."""
    new = _out_path(cfg, _agent_for_hash(cfg))
    legacy = _out_path(cfg, dict(cfg.agent))   # the raw overrides' hash, as versions before 2026-12-24 named it
    if legacy != new and (legacy / "config.yaml").exists() and not new.exists():
        return str(legacy)   # a run started by an earlier version resumes where it is
    return str(new)


def config_differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Keys (outside RUNTIME_KEYS) whose values differ between two resolved configs; nested dicts (the agent's
    spec) are compared leaf by leaf, so a changed preset names its differing fields, not two whole specs."""
    diffs = []
    for key in sorted(set(old) | set(new), key=lambda k: (k != "name", k)):  # the preset's name first
        if not prefix and key in RUNTIME_KEYS:
            continue
        if prefix == "agent." and key == "description":  # prose, not behaviour: an edited one must not block a resume
            continue
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return diffs
