"""Counts -> line integrals (cbct.preprocess): Poisson counts of a forward projection with flat
and dark fields converted back, bad pixels, cropping and binning with their geometry."""

from __future__ import annotations

import numpy as np
import pytest

import phantoms
from cbct import circular_geometry
from cbct.preprocess import (Preprocessor, bad_pixel_interpolator, bin_detector, crop_detector, line_integrals,
                             preprocessed_reader, to_counts)


@pytest.fixture(scope="module")
def scan():
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 6, endpoint=False), 200.0, 350.0, (0.8, 0.9), (20, 24))
    p = phantoms.ball(4.0, 0.2).line_integrals(geometry, device="cpu")  # exact chords, mm^-1 * mm
    return geometry, np.asarray(p, dtype=np.float64)


def _fields(shape, rng):
    dark = 1000.0 + 50.0 * rng.random(shape)
    flat = dark + 2.0e4 * (0.8 + 0.4 * rng.random(shape))  # a non-uniform beam and gain
    return flat, dark


def test_expected_counts_convert_back_exactly(scan):
    geometry, p = scan
    flat, dark = _fields(geometry.shape, np.random.default_rng(1))
    counts = to_counts(p, flat, dark)
    stats = {}
    out = line_integrals(counts, flat, dark, stats=stats)
    assert out.dtype == np.float32 and out.shape == p.shape
    np.testing.assert_allclose(out, p, atol=2e-6)
    assert stats["clipped"] == 0


def test_poisson_counts_with_averaged_flats_and_darks(scan):
    geometry, p = scan
    rng = np.random.default_rng(2)
    flat, dark = _fields(geometry.shape, rng)
    # 8 noisy flat frames and 8 dark frames, averaged by the preprocessor
    flats = rng.poisson(np.broadcast_to(flat - dark, (8, *geometry.shape))) + dark
    darks = rng.normal(dark, 2.0, (8, *geometry.shape))
    counts = to_counts(p, flat, dark, rng=rng)
    out = line_integrals(counts, flats, darks)
    # error of -log of a Poisson ratio: sqrt(1/N_I + 1/(8 N_F)) per pixel, N_I = (F-D) exp(-p)
    sigma = np.sqrt(1.0 / ((flat - dark) * np.exp(-p)) + 1.0 / (8 * (flat - dark)))
    z = (out - p) / sigma
    assert abs(z.mean()) < 0.1 and 0.85 < z.std() < 1.15
    # and far from what ignoring the dark field would give
    wrong = line_integrals(counts, flats)
    assert abs((wrong - p).mean()) > 20 * abs((out - p).mean())


def test_per_view_fields_and_air_region(scan):
    geometry, p = scan
    n = geometry.n_views
    drift = 1.0 + 0.05 * np.arange(n)  # the tube output drifts view to view
    flat = 50.0 + 1.0e4 * drift[:, None, None] * np.ones((n, *geometry.shape))
    dark = np.full((n, *geometry.shape), 50.0)
    counts = to_counts(p, flat, dark)
    np.testing.assert_allclose(line_integrals(counts, flat, dark, per_view=True), p, atol=2e-6)
    # averaged instead of per view: off by log(drift / mean drift)
    off = line_integrals(counts, flat, dark) - p
    np.testing.assert_allclose(off.mean(axis=(1, 2)), -np.log(drift / drift.mean()), atol=1e-5)
    # I0 from an air region (two columns at the edge the ball does not shadow) follows the drift
    assert np.all(p[:, :, :2] == 0)
    np.testing.assert_allclose(line_integrals(counts, dark=dark, per_view=True, air_region=(0, 20, 0, 2)), p, atol=2e-6)


def test_non_positive_counts_are_clipped_and_counted():
    counts = np.full((2, 3, 4), 1000.0)
    counts[0, 1, 2] = 10.0  # below the dark level
    counts[1, 0, 0] = 20.0  # equal to it
    stats = {}
    out = line_integrals(counts, np.full((3, 4), 1020.0), np.full((3, 4), 20.0), stats=stats)
    assert stats["clipped"] == 2
    np.testing.assert_allclose(out[0, 1, 2], -np.log(0.5 / 1000.0), rtol=1e-6)
    assert np.all(np.isfinite(out))


def test_bad_pixels_interpolated_linearly():
    nv, nu = 7, 9
    jj, ii = np.mgrid[0:nv, 0:nu]
    truth = (0.3 + 0.05 * ii + 0.02 * jj)[None].repeat(2, axis=0)  # linear along rows and columns
    mask = np.zeros((nv, nu), bool)
    mask[2, 3:6] = True  # a cluster inside a row
    mask[4, 0] = True  # at the edge: nearest good pixel
    mask[6, :] = True  # a whole dead row: along the columns
    data = truth.copy()
    data[:, mask] = 1e6
    fixed = bad_pixel_interpolator(mask)(data)
    np.testing.assert_allclose(fixed[:, 2], truth[:, 2], atol=1e-12)
    assert fixed[0, 4, 0] == pytest.approx(truth[0, 4, 1])  # edge: the neighbour's value
    np.testing.assert_allclose(fixed[:, 6], truth[:, 5], atol=1e-12)  # last row: nearest good row
    assert np.all(fixed[:, ~mask] == truth[:, ~mask])
    # through the preprocessor: a dead pixel whose flat is not above the dark is allowed
    flat = np.full((nv, nu), 1e4)
    flat[mask] = 0.0
    counts = to_counts(truth, flat, 0.0)
    out = line_integrals(counts, flat, bad_pixels=mask)
    np.testing.assert_allclose(out[:, 2], truth[:, 2], atol=1e-6)


def test_crop_and_binning_move_the_pixels_with_the_images(scan):
    geometry, p = scan
    centres = np.stack([geometry.pixel_centres(k) for k in range(geometry.n_views)])
    cropped_p, cropped = crop_detector(p, geometry, (3, 17, 5, 22))
    assert cropped.shape == (14, 17) and cropped_p.shape == (6, 14, 17)
    got = np.stack([cropped.pixel_centres(k) for k in range(6)])
    np.testing.assert_allclose(got, centres[:, 3:17, 5:22], atol=1e-9)
    binned_p, binned = bin_detector(p, geometry, (3, 5))  # 20 x 24 -> 6 x 4, a partial bin dropped
    assert binned.shape == (6, 4)
    np.testing.assert_allclose(binned.pixel_pitch_mm, [[4.0, 2.7]] * 6)
    got = np.stack([binned.pixel_centres(k) for k in range(6)])
    want = centres[:, :18, :20].reshape(6, 6, 3, 4, 5, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(binned_p, p[:, :18, :20].reshape(6, 6, 3, 4, 5).mean(axis=(2, 4)), rtol=1e-6)


def test_streamed_preprocessing_matches_the_whole_stack(scan):
    from cbct.io import open_projections_reader

    geometry, p = scan
    flat, dark = _fields(geometry.shape, np.random.default_rng(4))
    counts = to_counts(p, flat, dark).astype(np.float32)
    pre = Preprocessor(geometry.shape, 6, flat=flat, dark=dark, crop=(2, 18, 0, 24), binning=2)
    with preprocessed_reader(open_projections_reader(counts), pre) as reader:
        assert reader.shape == (6, 8, 12)
        blocks = np.concatenate([reader.read(0, 4), reader.read(4, 6)])
    whole, g = bin_detector(*crop_detector(p, geometry, (2, 18, 0, 24)), 2)
    np.testing.assert_allclose(blocks, whole, atol=2e-5)
    assert pre.geometry(geometry) == g


@pytest.mark.parametrize("kwargs, message", [
    (dict(flat=np.full((4, 5), 10.0), dark=np.full((4, 5), 20.0)), "flat field not brighter than the dark field"),
    (dict(flat=np.full((4, 6), 10.0)), "flat field: shape (1, 4, 6), expected the detector's (4, 5)"),
    (dict(flat=np.full((4, 5), 10.0), dark=np.zeros((3, 5))), "dark field: shape (1, 3, 5)"),
    (dict(flat=np.full((2, 4, 5), 10.0), per_view=True), "2 frames, expected one per view (3)"),
    (dict(), "give either a flat field or an air region"),
    (dict(air_region=(0, 5, 0, 2)), "air region: (0, 5, 0, 2) is not a non-empty window"),
    (dict(flat=np.ones((4, 5)), bad_pixels=np.zeros((5, 4))), "bad pixel mask: shape (5, 4)"),
    (dict(flat=np.ones((4, 5)), binning=(5, 1)), "binning: 5 x 1 is larger"),
])
def test_bad_fields_are_refused_in_one_line(kwargs, message):
    with pytest.raises(ValueError) as info:
        Preprocessor((4, 5), 3, **kwargs)
    assert message in str(info.value) and "\n" not in str(info.value)
