"""Neural network parts: encoders, actor, twin critic, latent transition and reward models."""

from metricrl.nets.encoders import (
    PixelEncoder,
    PostProcess,
    StateEncoder,
    delta_orthogonal_init,
    make_encoder,
    max_norm,
    pixels_to_float,
    weight_init,
)
from metricrl.nets.models import (
    EnsembleTransitionModel,
    RewardDecoder,
    StateRewardVarianceDecoder,
    TransitionModel,
    make_transition_model,
)
from metricrl.nets.sac import Actor, TwinQ

__all__ = [
    "Actor",
    "EnsembleTransitionModel",
    "PixelEncoder",
    "PostProcess",
    "RewardDecoder",
    "StateEncoder",
    "StateRewardVarianceDecoder",
    "TransitionModel",
    "TwinQ",
    "delta_orthogonal_init",
    "make_encoder",
    "pixels_to_float",
    "make_transition_model",
    "max_norm",
    "weight_init",
]
