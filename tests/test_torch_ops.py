"""cbct.torch_ops: the matched pair as torch.autograd.Functions, checked with
torch.autograd.gradcheck on a tiny CPU problem (finite differences of the forward projection
against the backprojection used as its gradient, and the other way round)."""

from __future__ import annotations

import numpy as np
import pytest

from cbct import Projector, VolumeGrid, circular_geometry

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module", params=["siddon", "joseph"])
def A(request):
    geometry = circular_geometry(np.linspace(0, np.pi, 3, endpoint=False), 40.0, 70.0, 1.5, (4, 5))
    return Projector(geometry, VolumeGrid((3, 4, 4), 1.0), method=request.param, device="cpu")


def test_forward_and_back_are_the_projector_and_keep_the_tensor_kind(A):
    from cbct.torch_ops import backproject, project

    x = torch.rand(A.domain_shape, dtype=torch.float64)
    y = project(x, A)
    assert isinstance(y, torch.Tensor) and y.dtype == torch.float64 and tuple(y.shape) == A.range_shape
    np.testing.assert_allclose(y.numpy(), A(x.numpy().astype(np.float32)), rtol=1e-6)
    b = torch.rand(A.range_shape, dtype=torch.float32)
    np.testing.assert_allclose(backproject(b, A).numpy(), A.T(b.numpy()), rtol=1e-6)


def test_gradcheck(A):
    from cbct.torch_ops import backproject, project

    # the operator is linear and computed in float32: central differences with a large step are
    # exact up to float32 rounding, so the tolerances are float32's, not the default float64 ones
    x = torch.rand(A.domain_shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: project(v, A), (x,), eps=0.5, atol=2e-4, rtol=1e-3)
    y = torch.rand(A.range_shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: backproject(p, A), (y,), eps=0.5, atol=2e-4, rtol=1e-3)


def test_a_least_squares_step_reduces_the_misfit(A):
    from cbct.torch_ops import project

    truth = torch.rand(A.domain_shape)
    b = project(truth, A)
    x = torch.zeros(A.domain_shape, requires_grad=True)
    loss = ((project(x, A) - b) ** 2).sum()
    loss.backward()
    np.testing.assert_allclose(x.grad.numpy(), -2 * A.T(b.numpy()), rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        x -= 1e-3 * x.grad
    assert ((project(x, A) - b) ** 2).sum() < loss


# -- framework arrays through the plain operators (cbct.frameworks) --------------------------------

def _problem():
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 8, endpoint=False), 40.0, 70.0, 1.5, (6, 8))
    return geometry, VolumeGrid((4, 5, 6), 1.0)


def test_torch_cpu_tensors_in_tensors_out():
    import cbct

    geometry, grid = _problem()
    volume = np.random.default_rng(0).random(grid.shape).astype(np.float32)
    t = torch.from_numpy(volume.copy())
    p = cbct.forward_project(t, geometry, grid, device="cpu")
    assert isinstance(p, torch.Tensor) and p.dtype == torch.float32
    np.testing.assert_array_equal(p.numpy(), cbct.forward_project(volume, geometry, grid, device="cpu"))
    b = cbct.backproject(p, geometry, grid, device="cpu")
    assert isinstance(b, torch.Tensor)
    np.testing.assert_array_equal(b.numpy(), cbct.backproject(p.numpy(), geometry, grid, device="cpu"))
    f = cbct.fdk(p.double(), geometry, grid, device="cpu")  # float64 converted to float32 by torch
    assert isinstance(f, torch.Tensor)
    np.testing.assert_allclose(f.numpy(), cbct.fdk(p.numpy(), geometry, grid, device="cpu"), rtol=1e-6, atol=1e-7)
    A = cbct.Projector(geometry, grid, method="joseph", device="cpu")
    assert isinstance(A(t), torch.Tensor) and isinstance(A.T(A(t)), torch.Tensor)
    np.testing.assert_array_equal(A.T(A(t)).numpy(), A.T(A(volume)))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device for torch")
def test_torch_cuda_tensors_stay_on_the_gpu():
    import cbct

    geometry, grid = _problem()
    t = torch.rand(grid.shape, device="cuda")
    p = cbct.forward_project(t, geometry, grid)
    assert p.is_cuda and p.device == t.device
    np.testing.assert_allclose(p.cpu().numpy(), cbct.forward_project(t.cpu().numpy(), geometry, grid, device="cpu"),
                               rtol=1e-4, atol=1e-5)
    assert cbct.fdk(p, geometry, grid).is_cuda and cbct.Projector(geometry, grid)(t).is_cuda
