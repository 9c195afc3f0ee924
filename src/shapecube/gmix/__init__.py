"""Gaussian-mixture galaxy models and fast numba kernels (our own ngmix-like engine)."""

from .kernels import CHI2_CUT, logpost_batch, render_flat, residuals_flat
from .models import (
    EXP_F,
    EXP_P,
    MODELS,
    distortion_from_e,
    get_model,
    mixture_T_over_rhalf2,
    model_image_reference,
    moments_from_e,
    pixel_coords,
    psf_variance,
)
from .stamps import F_MAX, T_MAX, StampSet, model_image

__all__ = [
    "CHI2_CUT",
    "EXP_F",
    "EXP_P",
    "F_MAX",
    "MODELS",
    "T_MAX",
    "StampSet",
    "distortion_from_e",
    "get_model",
    "logpost_batch",
    "mixture_T_over_rhalf2",
    "model_image",
    "model_image_reference",
    "moments_from_e",
    "pixel_coords",
    "psf_variance",
    "render_flat",
    "residuals_flat",
]
