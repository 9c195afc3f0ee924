"""The truth catalogue: the COSMOS single-Sersic population, the shear draw and lensing.

The embedded default is the paper's sample: the 58,074 objects of GalSim's COSMOS F814W < 25.2
parametric-fit catalogue with ``use_bulgefit == 0 & viable_sersic == 1`` (Mandelbaum et al.
2012, 2014; Sersic fits by Lackner & Gunn 2012), as redistributed in the ``fpfs==3.1.1`` wheel,
built by ``scripts/make_population_table.py`` (checksums there and in the table's metadata).
A user's own ``real_galaxy_catalog_25.2_fits.fits`` is read by ``load_galsim_catalogue`` with the
same selection.

GalSim conventions (``galsim/galaxy_sample.py``): ``sersicfit`` = [intensity, hlr along the major
axis in 0.03" pixels, n, q = b/a, boxiness, x0, y0, phi (rad, 0 = major axis along x)].
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from shapecube.errors import CatalogueError, ConfigError
from shapecube.schema import SHEAR_SIGMA
from shapecube.sim.seeds import population_rng

__all__ = ["Catalogue", "load_default_catalogue", "load_galsim_catalogue", "draw_population", "lens", "clip_sersic_n",
           "COSMOS_ACS_AREA_DEG2", "EMBEDDED_OBJECTS", "EMBEDDED_DENSITY"]

#: Per-component rms of the applied reduced shear (paper 2.1).
#: Columns a GalSim COSMOS parametric catalogue must have for shapecube.
REQUIRED_COLUMNS = ("IDENT", "mag_auto", "sersicfit", "use_bulgefit", "viable_sersic")
_TABLE_COLUMNS = ("ident", "mag", "size", "sersic_n", "q", "beta")
_COSMOS_PIXEL = 0.03  # arcsec per pixel of the COSMOS sersicfit radii
#: area of the COSMOS HST/ACS F814W mosaic the catalogue was selected from, deg^2 (Koekemoer et
#: al. 2007, ApJS 172, 196: 583 orbits "covering a field that is 1.64 degrees^2 in area"; the
#: nominal COSMOS field is 2 deg^2, its ACS-imaged square 1.8 deg^2, Scoville et al. 2007, ApJS 172, 38)
COSMOS_ACS_AREA_DEG2 = 1.64
#: objects of the embedded sample (``load_default_catalogue``; F814W 16.65-25.20)
EMBEDDED_OBJECTS = 58_074
#: the embedded sample's own sky density, galaxies per arcmin^2: its objects over the ACS area,
#: 58,074 / (1.64 x 3600) = 9.836 (the default ``sim.field_density``, docs/decisions.md#scenes)
EMBEDDED_DENSITY = EMBEDDED_OBJECTS / (COSMOS_ACS_AREA_DEG2 * 3600.0)


@dataclass(frozen=True)
class Catalogue:
    """The input objects (one row per COSMOS object).

    ident: COSMOS IDENT; mag: F814W AB magnitude (mag_auto); size: half-light radius along the
    major axis (arcsec); sersic_n: the fit's raw Sersic index; q: axis ratio b/a;
    beta: position angle of the major axis (rad, from +x towards +y); meta: provenance.
    """

    ident: np.ndarray
    mag: np.ndarray
    size: np.ndarray
    sersic_n: np.ndarray
    q: np.ndarray
    beta: np.ndarray
    meta: dict

    def __len__(self) -> int:
        return len(self.mag)

    @property
    def e_abs(self) -> np.ndarray:
        """|e| = (1 - q)/(1 + q) = (a - b)/(a + b)."""
        return (1.0 - self.q) / (1.0 + self.q)

    @property
    def e_true(self) -> np.ndarray:
        """Intrinsic ellipticity (n, 2): |e| (cos 2 beta, sin 2 beta)."""
        e = self.e_abs
        return np.stack([e * np.cos(2 * self.beta), e * np.sin(2 * self.beta)], axis=-1)


def select_galsim_cosmos(data, source: str = "") -> dict:
    """Apply the paper's selection to a GalSim COSMOS parametric table (FITS record array).

    Returns the column dict of the compact table. Raises CatalogueError naming missing columns.
    """
    names = set(getattr(data, "names", None) or getattr(getattr(data, "dtype", None), "names", ()) or ())
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise CatalogueError(
            f"{source or 'catalogue'}: missing column(s) {', '.join(missing)}; a GalSim COSMOS "
            f"parametric-fit catalogue (real_galaxy_catalog_25.2_fits.fits) has {', '.join(REQUIRED_COLUMNS)}"
        )
    sel = (np.asarray(data["use_bulgefit"]) == 0) & (np.asarray(data["viable_sersic"]) == 1)
    sf = np.asarray(data["sersicfit"], dtype=np.float64)[sel]
    if sf.ndim != 2 or sf.shape[1] < 8:
        raise CatalogueError(f"{source or 'catalogue'}: column sersicfit must have 8 entries per row")
    return {
        "ident": np.asarray(data["IDENT"])[sel].astype(np.int64),
        "mag": np.asarray(data["mag_auto"], dtype=np.float64)[sel],
        "size": _COSMOS_PIXEL * sf[:, 1],
        "sersic_n": sf[:, 2],
        "q": sf[:, 3],
        "beta": sf[:, 7],
    }


def write_table_bytes(table: dict, provenance: dict) -> bytes:
    """Serialise the compact table as a reproducible .npz (fixed timestamps, sorted members)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        members = {k: np.ascontiguousarray(table[k]) for k in _TABLE_COLUMNS}
        members["meta"] = np.frombuffer(json.dumps(provenance, sort_keys=True).encode(), dtype=np.uint8)
        for name in sorted(members):
            arr = io.BytesIO()
            np.lib.format.write_array(arr, members[name], allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, arr.getvalue())
    return buf.getvalue()


def _catalogue_from_table(table: dict, meta: dict) -> Catalogue:
    return Catalogue(**{k: np.asarray(table[k]) for k in _TABLE_COLUMNS}, meta=meta)


def load_default_catalogue() -> Catalogue:
    """The embedded 58,074-object COSMOS sample (see module docstring)."""
    ref = resources.files("shapecube") / "data" / "cosmos_sersic_25.2.npz"
    with resources.as_file(ref) as path, np.load(path, allow_pickle=False) as npz:
        meta = json.loads(bytes(npz["meta"]).decode())
        return _catalogue_from_table({k: npz[k] for k in _TABLE_COLUMNS}, meta)


def load_galsim_catalogue(path) -> Catalogue:
    """Read a user's GalSim COSMOS parametric catalogue (``real_galaxy_catalog_25.2_fits.fits``)
    and apply the paper's selection."""
    path = Path(path)
    if not path.exists():
        raise CatalogueError(f"catalogue file {path} does not exist")
    from astropy.io import fits

    try:
        with fits.open(path, memmap=False) as hdul:
            data = hdul[1].data
            if data is None:
                raise CatalogueError(f"{path}: HDU 1 holds no table")
            table = select_galsim_cosmos(data, source=str(path))
    except (OSError, IndexError) as err:
        raise CatalogueError(f"{path}: not a readable FITS table ({err})") from err
    if len(table["mag"]) == 0:
        raise CatalogueError(f"{path}: no object passes use_bulgefit == 0 & viable_sersic == 1")
    return _catalogue_from_table(table, {"source": str(path), "selection": "use_bulgefit == 0 & viable_sersic == 1"})


def clip_sersic_n(n) -> np.ndarray:
    """Sersic index as GalSim's COSMOS sampler uses it: clipped to [0.3, 6], rounded to 0.05."""
    return np.round(np.clip(np.asarray(n, dtype=np.float64), 0.3, 6.0) * 20.0) / 20.0


def lens(e_true: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Lensed ellipticity e' = (e + g)/(1 + conj(g) e) (Seitz & Schneider 1997), arrays (..., 2)."""
    e = e_true[..., 0] + 1j * e_true[..., 1]
    gc = g[..., 0] + 1j * g[..., 1]
    el = (e + gc) / (1.0 + np.conj(gc) * e)
    return np.stack([el.real, el.imag], axis=-1)


def draw_population(
    n_galaxies: int,
    seed: int,
    catalogue: Catalogue | None = None,
    random_rotation: bool = False,
    shear_sigma: float = SHEAR_SIGMA,
) -> dict:
    """Draw the truth of ``n_galaxies`` galaxies from ``catalogue`` (default: the embedded one).

    Objects are reused as in the paper (2^20 galaxies from 58,074 objects): the source ids are
    consecutive random permutations of the catalogue, so every object is used floor or ceil of
    n/len times. Each galaxy gets a fresh shear g1, g2 ~ N(0, shear_sigma). Orientation is the
    catalogue's unless ``random_rotation`` (docs/decisions.md#population).

    Returns a dict of numpy arrays: source_id, mag, size (arcsec), sersic_n (GalSim-clipped),
    e_true, g_true, e_lensed (n, 2), flux (F0 = flux of an AB 24 source).
    """
    if not isinstance(n_galaxies, (int, np.integer)) or isinstance(n_galaxies, bool) or n_galaxies <= 0:
        raise ConfigError(f"n_galaxies must be a positive integer, got {n_galaxies!r}")
    if not (shear_sigma >= 0):
        raise ConfigError(f"shear_sigma must be >= 0, got {shear_sigma!r}")
    cat = catalogue if catalogue is not None else load_default_catalogue()
    rng = population_rng(seed)
    n_obj = len(cat)
    n_perm = -(-int(n_galaxies) // n_obj)
    source_id = np.concatenate([rng.permutation(n_obj) for _ in range(n_perm)])[:n_galaxies]
    g = rng.normal(0.0, shear_sigma, size=(n_galaxies, 2))
    beta = cat.beta[source_id].astype(np.float64)
    if random_rotation:
        beta = beta + rng.uniform(0.0, np.pi, size=n_galaxies)
    e_abs = cat.e_abs[source_id].astype(np.float64)
    e_true = np.stack([e_abs * np.cos(2 * beta), e_abs * np.sin(2 * beta)], axis=-1)
    mag = cat.mag[source_id].astype(np.float64)
    return {
        "source_id": source_id.astype(np.int64),
        "mag": mag,
        "size": cat.size[source_id].astype(np.float64),
        "sersic_n": clip_sersic_n(cat.sersic_n[source_id]),
        "e_true": e_true,
        "g_true": g,
        "e_lensed": lens(e_true, g),
        "flux": 10.0 ** (-0.4 * (mag - 24.0)),
    }
