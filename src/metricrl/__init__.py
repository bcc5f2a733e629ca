"""metricrl: behavioral metric learning in deep RL under distractions (Luo et al., RLC 2025)."""

__version__ = "0.1.0"
