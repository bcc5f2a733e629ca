"""Agents: MethodSpec (Table 1 as data), presets, and the one composing agent."""

from metricrl.agents.agent import Agent, Batch, make_agent
from metricrl.agents.presets import BENCHMARKED, get_preset, list_presets, load_plugins, register_preset
from metricrl.agents.spec import MethodSpec

__all__ = ["BENCHMARKED", "Agent", "Batch", "MethodSpec", "get_preset", "list_presets", "load_plugins",
           "make_agent", "register_preset"]
