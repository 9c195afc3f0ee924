"""Deterministic per-galaxy random streams.

One master seed is scrambled with the galaxy index and a stream name into an independent
seed (numpy ``SeedSequence``), so any chunk of the cube recomputes bit-identically on any
worker, whatever the chunking (as GalSim's config does with its per-object seeds).
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["galaxy_seed", "galaxy_rng", "population_rng"]


def _stream_key(stream: str) -> int:
    return zlib.crc32(stream.encode())


def galaxy_seed(seed: int, index: int, stream: str) -> int:
    """A 63-bit integer seed for galaxy ``index`` and the named ``stream``
    ("noise", "mcmc", ...); suitable for ``galsim.BaseDeviate``."""
    ss = np.random.SeedSequence([int(seed), int(index), _stream_key(stream)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def galaxy_rng(seed: int, index: int, stream: str) -> np.random.Generator:
    """A numpy Generator for galaxy ``index`` and the named ``stream``."""
    ss = np.random.SeedSequence([int(seed), int(index), _stream_key(stream)])
    return np.random.Generator(np.random.PCG64(ss))


def population_rng(seed: int) -> np.random.Generator:
    """The Generator of the population draw (objects, shears) for a whole run."""
    ss = np.random.SeedSequence([int(seed), _stream_key("population")])
    return np.random.Generator(np.random.PCG64(ss))
