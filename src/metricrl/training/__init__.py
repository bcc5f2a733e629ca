"""Training: replay buffer, run configuration, the training loop, checkpoints and metric sinks."""

from metricrl.training.config import ConfigError, TrainConfig, build_config, parse_overrides

__all__ = ["ConfigError", "TrainConfig", "build_config", "parse_overrides", "train"]


def train(cfg):
    """Run (or resume) one experiment; returns its run directory. ``cfg``: a TrainConfig from build_config, a dict
    of overrides, or a list of 'key=value' strings as on the command line (see metricrl.training.trainer)."""
    from metricrl.training.trainer import train as _train

    return _train(cfg)
