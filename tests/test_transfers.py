"""Host <-> device copies (cbct.device.to_device / to_host): exact round trips through the pinned
staging on CUDA (many pieces, odd sizes, a preallocated out, a kernel queued just before the
download), the CPU's zero-copy semantics, and the finiteness check that guards every upload."""

from __future__ import annotations

import numpy as np
import pytest

from cbct.device import cuda_available, init_warp, to_device, to_host
from cbct.projectors import _all_finite, _host_float32

wp = init_warp()
needs_cuda = pytest.mark.skipif(not cuda_available(), reason="no CUDA GPU")


def test_cpu_upload_shares_memory_and_download_fills_out():
    host = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    on_cpu = to_device(host, "cpu")
    host[0, 0, 0] = 99.0  # zero-copy on the CPU: the Warp array sees it
    assert on_cpu.numpy()[0, 0, 0] == 99.0
    out = np.zeros(24, dtype=np.float32)
    got = to_host(on_cpu, out=out)
    assert got.shape == (2, 3, 4) and np.shares_memory(got, out)
    np.testing.assert_array_equal(got, host)
    # a float64 or non-contiguous input is converted, not shared
    converted = to_device(np.arange(6.0).reshape(2, 3).T, "cpu")
    np.testing.assert_array_equal(converted.numpy(), np.arange(6.0).reshape(2, 3).T.astype(np.float32))


@pytest.mark.parametrize("bad, what", [(np.zeros(23, np.float32), "23"), (np.zeros(24, np.float64), "float64"),
                                       (np.zeros((4, 6), np.float32).T, "(6, 4)")])
def test_download_refuses_an_out_it_cannot_fill(bad, what):
    with pytest.raises(ValueError, match=r"^out: expected a writable C-contiguous float32 numpy array of 24 elements"
                                         rf".*{what}"):
        to_host(wp.zeros((2, 3, 4), dtype=wp.float32, device="cpu"), out=bad)


def test_finiteness_check_in_pieces_finds_one_bad_value_anywhere():
    values = np.random.default_rng(0).random(3 * (1 << 20) + 77).astype(np.float32)
    assert _all_finite(values)
    for where in (0, 1 << 20, values.size - 1):
        for bad in (np.nan, np.inf, -np.inf):
            broken = values.copy()
            broken[where] = bad
            assert not _all_finite(broken), (where, bad)
    broken = values[:0]  # empty
    assert _all_finite(broken)
    with pytest.raises(ValueError, match="^vol: contains non-finite values"):
        v = values.copy()
        v[2 << 20] = np.nan
        _host_float32("vol", v, v.shape, "")


@needs_cuda
@pytest.mark.parametrize("size, stage", [(1000, 64), ((1 << 18) + 1, 10007), (3 * (1 << 18) + 12345, 1 << 16),
                                         (5 * (1 << 18), 1 << 18)])
def test_cuda_round_trip_through_the_staging_is_exact(size, stage):
    host = np.random.default_rng(size).standard_normal(size).astype(np.float32)
    dev = to_device(host.reshape(-1, 1) if size % 2 else host, "cuda", stage_elements=stage)
    host_before = host.copy()
    host[:] = 0.0  # the upload has finished when to_device returns
    np.testing.assert_array_equal(dev.numpy().reshape(-1), host_before)  # Warp's own (pageable) download
    np.testing.assert_array_equal(to_host(dev, stage_elements=stage).reshape(-1), host_before)
    out = np.full(size, -1.0, dtype=np.float32)
    assert np.shares_memory(to_host(dev, out=out, stage_elements=stage), out)
    np.testing.assert_array_equal(out, host_before)
    out[:] = -1.0  # buffers of this call only (the streaming paths, which book them)
    to_host(dev, out=out, stage_elements=stage, keep_staging=False)
    np.testing.assert_array_equal(out, host_before)


@needs_cuda
def test_cuda_download_waits_for_the_kernel_queued_before_it():
    n = 3 * (1 << 18) + 5
    dev = wp.zeros(n, dtype=wp.float32, device="cuda")
    for k in range(4):  # each fill is queued on the stream; the download must see the last
        dev.fill_(float(k + 1))
        got = to_host(dev, stage_elements=1 << 16)
        assert np.all(got == k + 1), k
    # and two arrays through the same staging in turn keep their own contents
    a = to_device(np.full(n, 2.0, np.float32), "cuda", stage_elements=1 << 16)
    b = to_device(np.full(n, 3.0, np.float32), "cuda", stage_elements=1 << 16)
    assert np.all(to_host(a, stage_elements=1 << 16) == 2.0) and np.all(to_host(b, stage_elements=1 << 16) == 3.0)
