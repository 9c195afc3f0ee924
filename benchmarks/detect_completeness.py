"""Measurements behind the detection defaults (docs/decisions.md#detection).

On scenes drawn directly with GalSim (tests/fit/scene_reference.py: exponential galaxies, the
surveys' PSFs and sky-only Gaussian noise), for each survey and jointly:

* the time of one ``detect`` per stamp;
* spurious detections per stamp on pure noise;
* completeness (the fraction of galaxies matched, ``match_to_truth``) against magnitude;
* the fraction of pairs of equal galaxies separated (both matched) against their separation;
* the same for a chi^2 detection image (Szalay, Connolly & Szokoly 1999), the alternative to the
  union of catalogues that ``joint_detections`` uses.

    PYTHONPATH=src python benchmarks/detect_completeness.py [--n 100] [--lsst-kernel 0.7] [--euclid-kernel 0.2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fit"))
from scene_reference import mag_flux, noiseless_scene, noisy_scene  # noqa: E402

from shapecube.fit import detect as det  # noqa: E402
from shapecube.sim.survey import EUCLID, LSST  # noqa: E402

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
NTHRESH = [32]


def run_scene(ims, kernels, chi2=False):
    """{survey, "joint"[, "chi2"]: Detections} of one scene's stamps."""
    out = {name: det.detect(*ims[name], S.pixel_scale, kernel_fwhm=kernels[name], source=name,
                            deblend_nthresh=NTHRESH[0])
           for name, S in SURVEYS.items()}
    out["joint"] = det.joint_detections(out["lsst"], out["euclid"])
    if chi2:
        out["chi2"] = chi2_detect(ims, kernels)
    return out


def _snr_image(image, weight, kernel):
    from scipy.ndimage import correlate

    return correlate(image * weight, kernel, mode="constant") / np.sqrt(correlate(weight, kernel**2, mode="constant"))


def chi2_detect(ims, kernels):
    """The chi^2 image of the two matched-filter S/N images on the Euclid grid (LSST's replicated
    2 x 2), Gaussianised (z with the same tail probability as chi^2 with 2 degrees of freedom)
    and detected at the same threshold."""
    import sep
    from scipy.stats import norm

    nu = {}
    for name, S in SURVEYS.items():
        fwhm = max(det.KERNEL_FWHM, det.KERNEL_MIN_FWHM_PX * S.pixel_scale) if kernels[name] is None else kernels[name]
        fwhm_px = fwhm / S.pixel_scale
        nu[name] = _snr_image(*ims[name], det.gaussian_kernel(fwhm_px))
    up = np.repeat(np.repeat(nu["lsst"], 2, 0), 2, 1)
    chi = np.sqrt(up**2 + nu["euclid"] ** 2)
    # the threshold on sqrt(chi^2) with the tail probability of THRESHOLD sigma: chi^2 with 2
    # degrees of freedom has P(> t^2) = exp(-t^2 / 2)
    t = np.sqrt(-2.0 * norm.logsf(det.THRESHOLD))
    objs, seg = sep.extract(np.ascontiguousarray(chi), t, err=np.ones_like(chi), minarea=det.MINAREA,
                            filter_kernel=None, segmentation_map=True, deblend_nthresh=NTHRESH[0])
    h = EUCLID.pixel_scale
    x = (objs["x"] - 31.5) * h
    y = (objs["y"] - 31.5) * h
    n = len(objs)
    nan = np.full(n, np.nan)
    return det.Detections(x=x, y=y, flux=nan, flux_err=nan, x2=nan, y2=nan, xy=nan, a=nan, b=nan, theta=nan,
                          snr=nan, sep_flags=objs["flag"], segmentation=seg.astype(np.int32), pixel_scale=h,
                          source="chi2")


def timing(kernels, rng, repeat=200):
    gal = [(0.0, 0.0, mag_flux(24.0), 0.3, 0.1, 0.0)]
    for name, S in SURVEYS.items():
        im, w = noisy_scene(S, gal, rng)
        det.detect(im, w, S.pixel_scale, kernel_fwhm=kernels[name])
        t = time.perf_counter()
        for _ in range(repeat):
            det.detect(im, w, S.pixel_scale, kernel_fwhm=kernels[name])
        print(f"time detect {name} ({S.stamp_size}^2 px): {(time.perf_counter() - t) / repeat * 1e3:.2f} ms / stamp")
    ims = {name: noisy_scene(S, gal, rng) for name, S in SURVEYS.items()}
    t = time.perf_counter()
    for _ in range(repeat // 4):
        run_scene(ims, kernels)
    print(f"time both + joint: {(time.perf_counter() - t) / (repeat // 4) * 1e3:.2f} ms / scene")


def spurious(kernels, rng, n):
    counts = {}
    for _ in range(n):
        ims = {name: noisy_scene(S, [], rng, noiseless=np.zeros((S.stamp_size,) * 2)) for name, S in SURVEYS.items()}
        for key, d in run_scene(ims, kernels, chi2=True).items():
            counts[key] = counts.get(key, 0) + len(d)
    print("spurious per stamp on pure noise:", {k: v / n for k, v in counts.items()}, f"({n} fields)")


def completeness(kernels, rng, n, hlr):
    mags = (24.0, 25.0, 25.2, 25.5, 26.0, 26.5, 27.0)
    print(f"completeness (hlr {hlr}\", e 0.2, {n} per mag): mag  " + "  ".join(f"{k:>6}" for k in
                                                                            ("lsst", "euclid", "joint", "chi2")))
    for mag in mags:
        gal = [(0.0, 0.0, mag_flux(mag), hlr, 0.2, 0.0)]
        clean = {name: noiseless_scene(S, gal) for name, S in SURVEYS.items()}
        hits = {}
        for _ in range(n):
            ims = {name: noisy_scene(S, gal, rng, clean[name]) for name, S in SURVEYS.items()}
            for key, d in run_scene(ims, kernels, chi2=True).items():
                m = det.match_to_truth(d, [[0.0, 0.0]])
                hits[key] = hits.get(key, 0) + int(m.truth_outcome[0] == det.MATCHED)
        print(f"  {mag:5.1f}  " + "  ".join(f"{hits[k] / n:6.2f}" for k in ("lsst", "euclid", "joint", "chi2")))


def pairs(kernels, rng, n, mag=23.0, hlr=0.2, dmag=0.0):
    print(f"pairs separated (mag {mag} and {mag + dmag}, hlr {hlr}\", {n} per separation): sep  "
          + "  ".join(f"{k:>6}" for k in ("lsst", "euclid", "joint", "chi2")))
    for s in np.arange(0.2, 1.61, 0.1):
        hits = {}
        for _ in range(n):
            phi = rng.uniform(0, np.pi)
            dx, dy = 0.5 * s * np.cos(phi), 0.5 * s * np.sin(phi)
            gal = [(dx, dy, mag_flux(mag), hlr, 0.0, 0.0), (-dx, -dy, mag_flux(mag + dmag), hlr, 0.0, 0.0)]
            ims = {name: noisy_scene(S, gal, rng) for name, S in SURVEYS.items()}
            for key, d in run_scene(ims, kernels, chi2=True).items():
                m = det.match_to_truth(d, [[dx, dy], [-dx, -dy]])
                hits[key] = hits.get(key, 0) + int(np.all(m.truth_outcome == det.MATCHED))
        print(f"  {s:4.1f}  " + "  ".join(f"{hits[k] / n:6.2f}" for k in ("lsst", "euclid", "joint", "chi2")))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--lsst-kernel", type=float, default=None, help="matched-filter FWHM (arcsec; default detect's)")
    ap.add_argument("--euclid-kernel", type=float, default=None, help="matched-filter FWHM (arcsec; default detect's)")
    ap.add_argument("--hlr", type=float, default=0.25)
    ap.add_argument("--nthresh", type=int, default=32, help="sep's deblend_nthresh")
    ap.add_argument("--only", default="timing,spurious,completeness,pairs")
    args = ap.parse_args()
    kernels = {"lsst": args.lsst_kernel, "euclid": args.euclid_kernel}
    NTHRESH[0] = args.nthresh
    rng = np.random.default_rng(2024)
    print(f"matched-filter FWHM (arcsec, None: {det.KERNEL_FWHM}\", >= {det.KERNEL_MIN_FWHM_PX} px): {kernels}; threshold {det.THRESHOLD}, "
          f"minarea {det.MINAREA}, deblend_nthresh {args.nthresh}")
    only = args.only.split(",")
    if "timing" in only:
        timing(kernels, rng)
    if "spurious" in only:
        spurious(kernels, rng, 4 * args.n)
    if "completeness" in only:
        completeness(kernels, rng, args.n, args.hlr)
    if "pairs" in only:
        pairs(kernels, rng, max(args.n // 5, 10))
        pairs(kernels, rng, max(args.n // 5, 10), dmag=1.0)


if __name__ == "__main__":
    main()
