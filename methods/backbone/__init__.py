"""The shared diffusion backbone: temporal U-Net, diffusion process on diffusers schedulers, normaliser, EMA.

Nothing here knows about an environment or a task: trajectories are ``(batch, horizon, transition_dim)`` tensors in
normalised space; which dimensions are states or actions is the planners' business.
"""

from methods.backbone.diffusion import (
    SAMPLERS,
    DiffusionConfig,
    GaussianDiffusion,
    Guidance,
    GuideContext,
    Inpaint,
    LossContext,
    SampleOutput,
    make_inpaint,
    make_loss_weights,
)
from methods.backbone.hooks import PureReward
from methods.backbone.ema import EMA
from methods.backbone.normalizer import Normalizer
from methods.backbone.unet import TemporalUnet, count_parameters

__all__ = [
    "SAMPLERS",
    "DiffusionConfig",
    "EMA",
    "GaussianDiffusion",
    "Guidance",
    "GuideContext",
    "Inpaint",
    "LossContext",
    "Normalizer",
    "PureReward",
    "SampleOutput",
    "TemporalUnet",
    "count_parameters",
    "make_inpaint",
    "make_loss_weights",
]
