"""The user's own methods and tasks: modules named in ``$METRICRL_PLUGINS`` or installed under the
``metricrl.plugins`` entry-point group, imported once per process the first time a name is not found (a preset,
a distance or a task), so that every process of a run (trainer, sweep, resume, evaluate) sees them."""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from pathlib import Path

_PLUGINS_LOADED = False
PLUGIN_ENV = "METRICRL_PLUGINS"
PLUGIN_GROUP = "metricrl.plugins"


def load_plugins() -> list[str]:
    """Import the user's own methods and tasks once per process, so that `metricrl train agent=<theirs>
    task=<theirs>`, sweeps (whose trainers inherit the environment), resume and `metricrl evaluate` find their
    presets, distances and tasks: the modules or ``.py`` files listed in ``$METRICRL_PLUGINS`` (comma-separated)
    and every entry point of the ``metricrl.plugins`` group (an installed package of methods). Returns what was
    imported."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return []
    _PLUGINS_LOADED = True  # first: a plugin calling get_preset() while it is imported must not recurse
    done = []
    from importlib.metadata import entry_points

    for ep in entry_points(group=PLUGIN_GROUP):
        try:
            ep.load()
        except Exception as e:  # noqa: BLE001 - name the plugin, whatever it raised
            raise ValueError(f"metricrl plugin entry point {ep.name!r} ({ep.value}) failed to import: "
                             f"{type(e).__name__}: {e}") from e
        done.append(ep.value)
    for item in _entries(os.environ.get(PLUGIN_ENV)):
        try:
            if _is_path(item):
                path = _absolute(item)
                if not path.is_file():
                    raise FileNotFoundError(f"no such file {path}")
                name = f"metricrl_plugin_{path.stem}"
                spec = importlib.util.spec_from_file_location(name, path)
                module = importlib.util.module_from_spec(spec)
                sys.modules[name] = module
                spec.loader.exec_module(module)
            else:
                importlib.import_module(item)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{PLUGIN_ENV}: cannot import {item!r} ({type(e).__name__}: {e}); it lists modules "
                             "or .py files that register presets, distances or tasks") from e
        done.append(item)
    return done


def _entries(value: str | None) -> list[str]:
    """The comma-separated entries of a ``METRICRL_PLUGINS`` value, each once, blanks dropped."""
    return [x for x in dict.fromkeys(x.strip() for x in (value or "").split(",")) if x]


def _is_path(item: str) -> bool:
    return item.endswith(".py") or os.sep in item


def _absolute(item: str) -> Path:
    return Path(item).expanduser().resolve()


def absolute_plugin_env(value: str | None = None) -> str | None:
    """``$METRICRL_PLUGINS`` (or ``value``) with its file paths made absolute, module names kept: what a trainer
    started in another working folder (a Ray worker's is its raylet's) must be given. None when unset or empty."""
    items = _entries(os.environ.get(PLUGIN_ENV) if value is None else value)
    return ",".join(str(_absolute(x)) if _is_path(x) else x for x in items) if items else None
