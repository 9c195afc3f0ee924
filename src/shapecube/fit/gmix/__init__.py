"""Gaussian-mixture galaxy models and fast numba kernels (our own ngmix-like engine).

Modules: ``models`` (mixture coefficients, numpy reference images), ``prior`` (the fit's prior,
the one definition), ``psfmix`` (``PsfMixture``: a stamp's PSF as a Gaussian mixture),
``stamps`` (``StampSet``: a fit's stamps packed for the kernels, and the Python entry points;
``GroupSet``: the same for K objects fitted at once);
the numba kernels by job: ``mixture`` (a mixture on a pixel grid, shared), ``likelihood``
(batched log-posteriors, truncation bound), ``render`` (model images, residuals), ``multi``
(the group fit's log-posterior, images and residuals: K objects' mixtures on the same stamps).
The samplers that call these kernels are ``shapecube.fit.samplers``. ``_cache`` keeps numba's
on-disk cache in step with these sources (numba alone would miss an edit of a callee in another
module).
"""

from pathlib import Path as _Path

from ._cache import drop_if_stale as _drop_if_stale
from .likelihood import logpost_batch
from .mixture import CHI2_CUT
from .models import (
    EXP_F,
    EXP_P,
    MODELS,
    distortion_from_e,
    get_model,
    mixture_T_over_rhalf2,
    moments_from_e,
    pixel_coords,
    psf_variance,
)
from .prior import F_MAX, T_MAX, Prior
from .psfmix import PsfMixture
from .render import render_flat, residuals_flat
from .stamps import GroupSet, StampSet, model_image

__all__ = [
    "CHI2_CUT",
    "EXP_F",
    "EXP_P",
    "F_MAX",
    "GroupSet",
    "MODELS",
    "Prior",
    "PsfMixture",
    "T_MAX",
    "StampSet",
    "distortion_from_e",
    "get_model",
    "logpost_batch",
    "mixture_T_over_rhalf2",
    "model_image",
    "moments_from_e",
    "pixel_coords",
    "psf_variance",
    "render_flat",
    "residuals_flat",
]

# numba compiles or loads a kernel at its first call, never at import: checking here is in time
_drop_if_stale(_Path(__file__).parent)
