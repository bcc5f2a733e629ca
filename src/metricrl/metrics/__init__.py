"""Behavioural-metric parts: distances by name and the metric loss."""

from metricrl.metrics.distances import (
    angle,
    check_distance,
    get_distance,
    huber,
    list_distances,
    metric_bound,
    register_distance,
    transition_distance,
)
from metricrl.metrics.metric_loss import METRIC_LOSSES, MetricConfig, metric_loss, metric_target, sample_permutation

__all__ = ["METRIC_LOSSES", "MetricConfig", "angle", "check_distance", "get_distance", "huber", "list_distances",
           "metric_bound", "metric_loss", "metric_target", "register_distance", "sample_permutation",
           "transition_distance"]
