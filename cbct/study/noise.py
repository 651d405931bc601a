"""Photon noise shared by every case of a noisy study (common random numbers)."""

from __future__ import annotations

import numpy as np

from .config import StudyConfig

__all__ = ["noise_seed", "study_noise", "noise_summary"]


# (robots.errors.draw_unit_errors: default_rng(seed)) and the two scans from each other
_NOISE_TAG = 0x6E6F697365  # "noise"
_NOISE_SCANS = {"scan": 1, "mtf": 2, "markers": 3}
_NOISE_KEYS = ("noise_i0", "noise_electronic_sigma", "noise_density")


def noise_seed(seed: int, scan: str = "scan") -> int:
    """The :func:`cbct.noise.transmission_noise` seed of study seed ``seed``, for the phantom's
    scan (``"scan"``), the sine phantom's MTF scan (``"mtf"``) or the marker-calibration scan
    (``"markers"``): a hash of both, independent of
    the positioning-error draws of the same seed and the same for every case."""
    return int(np.random.SeedSequence([_NOISE_TAG, _NOISE_SCANS[scan], int(seed)]).generate_state(1, np.uint64)[0])


def study_noise(nominal_projections: np.ndarray, config: StudyConfig, seed: int, scan: str = "scan") -> np.ndarray:
    """Seed ``seed``'s transmission noise, in the phantom's line-integral units, that every case of
    a noisy study adds to its noise-free projections (``float32``, the shape of the stack).

    It is drawn on the error-free projections ``p`` (the same bits whichever case asks for it;
    recomputed per case x seed, about a second at the default size, rather than held for every
    seed): ``transmission_noise(D p, noise_i0,
    seed=noise_seed(seed, scan), electronic_sigma=...) / D - p`` with ``D = noise_density`` (the
    attenuation in 1/mm of density 1).  Case 1 (no positioning error) therefore gets exactly
    transmission noise of its own projections, and every case at a seed gets the same noise, so
    differences between cases are positioning error, not noise sampling (common random numbers,
    as for the error draws).  The price: an error case's noise has the Poisson statistics of the
    nominal ray through each pixel rather than of its shifted ray, which differ only where the
    shift crosses an edge (a second-order effect on the metrics).  Calling ``transmission_noise``
    on each case's own projections with one seed would not share the noise: numpy's Poisson
    sampler uses a varying number of random numbers per draw, so the streams part as soon as the
    expected counts differ.
    """
    from ..noise import transmission_noise

    density = np.float32(config.noise_density)
    scaled = np.multiply(nominal_projections, density, dtype=np.float32)
    noise = transmission_noise(scaled, config.noise_i0, seed=noise_seed(seed, scan),
                               electronic_sigma=config.noise_electronic_sigma)
    noise -= scaled
    noise /= density
    return noise

def noise_summary(config: StudyConfig) -> dict | None:
    """What results.json records about the projection noise (None: noise-free projections)."""
    if config.noise_i0 is None:
        return None
    from ..noise import DEFAULT_MIN_COUNTS

    return {
        "model": "transmission: counts = Poisson(i0 exp(-D p)) + Normal(0, electronic_sigma^2), "
                 "noisy D p = -log(max(counts, min_counts) / i0), D = density_per_mm (cbct.noise.transmission_noise); "
                 "drawn on the error-free projections and added to every case's (cbct.study.study_noise); "
                 "the gold standard is noise-free",
        "i0": float(config.noise_i0),
        "electronic_sigma": float(config.noise_electronic_sigma),
        "density_per_mm": float(config.noise_density),
        "min_counts": DEFAULT_MIN_COUNTS,
        "seeds": "study seed s -> cbct.study.noise_seed(s, 'scan') and noise_seed(s, 'mtf'), the same for every case",
    }

