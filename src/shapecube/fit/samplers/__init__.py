"""The MCMC samplers of the fit, in numba, on the batched log-posterior of ``shapecube.fit.gmix``:
``emcee_numba`` (the paper's emcee, stock emcee's chains bit for bit; its step kernel
``redblue``) and ``stretch`` (shapecube's own stretch-move sampler, plain and with delayed
acceptance). ``shapecube.fit.mcmc`` picks one by ``FitConfig.sampler``."""

from pathlib import Path as _Path

from shapecube.fit.gmix._cache import drop_if_stale as _drop_if_stale

# these kernels call the likelihood's: their cache goes when either folder's sources change
_drop_if_stale(_Path(__file__).parent, also=(_Path(__file__).parents[1] / "gmix",))
