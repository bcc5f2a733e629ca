"""YAML with YAML 1.2 floats: ``1e-4``, ``1E5`` and ``-2e+3`` are numbers (PyYAML's YAML 1.1 rules read them as
strings, so ``agent.encoder_lr=1e-4`` or ``lr: 1e-4`` in a sweep file would arrive as text)."""

from __future__ import annotations

import re
from typing import Any

import yaml


class Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """``yaml.SafeLoader`` plus exponent floats without a decimal point; libyaml's parser where PyYAML has it
    (15x faster: 0.5 vs 7.8 ms per run config.yaml, which a report of a whole sweep reads thousands of)."""


Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


class _PyLoader(yaml.SafeLoader):
    """The pure-Python loader with the same resolvers: for text libyaml cannot encode (a lone surrogate, as argv
    holds for non-UTF-8 path bytes), where it would raise UnicodeEncodeError instead of a YAMLError."""


_PyLoader.yaml_implicit_resolvers = Loader.yaml_implicit_resolvers


def load(text: str) -> Any:
    """``yaml.safe_load`` with :class:`Loader`."""
    try:
        return yaml.load(text, Loader=Loader)
    except UnicodeEncodeError:
        return yaml.load(text, Loader=_PyLoader)


__all__ = ["Loader", "load"]
