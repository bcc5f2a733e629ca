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


class _Unique:
    """Refuses a key given twice in one mapping (YAML keeps the last silently: `grid: {agent: [sac], agent:
    [simsr]}` ran only simsr)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for key_node, _ in node.value:
                try:
                    key = self.construct_object(key_node, deep=True)
                    hash(key)
                except (TypeError, yaml.YAMLError):
                    continue   # an unhashable or odd key: the base constructor says what is wrong with it
                if key in seen and key != "<<":
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"found the key {key!r} twice (first on line {seen[key] + 1}): YAML would keep the last one "
                        "silently; merge the two", key_node.start_mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep)


class UniqueLoader(_Unique, Loader):
    pass


class _PyUniqueLoader(_Unique, _PyLoader):
    pass


def load(text: str, unique_keys: bool = False) -> Any:
    """``yaml.safe_load`` with :class:`Loader`; ``unique_keys``: a key twice in one mapping is a YAMLError
    (hand-written files such as sweeps)."""
    try:
        return yaml.load(text, Loader=UniqueLoader if unique_keys else Loader)
    except UnicodeEncodeError:
        return yaml.load(text, Loader=_PyUniqueLoader if unique_keys else _PyLoader)


__all__ = ["Loader", "UniqueLoader", "load"]
