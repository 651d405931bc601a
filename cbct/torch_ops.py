"""The matched projector pair as differentiable PyTorch operations (extra ``torch``).

``project(volume, A)`` is ``A(volume)`` and ``backproject(projections, A)`` is ``A.T(projections)``
for a :class:`cbct.Projector` ``A`` (``method="siddon"`` or ``"joseph"``, whose transpose is the
exact adjoint), as ``torch.autograd.Function``\\ s: the gradient of the forward projection is the
backprojection and vice versa, so a reconstruction network or a learned prior can sit on either
side of the scanner model::

    A = cbct.Projector(geometry, grid, method="joseph")
    volume = torch.zeros(grid.shape, requires_grad=True)
    loss = ((cbct.torch_ops.project(volume, A) - measured) ** 2).sum()
    loss.backward()                       # volume.grad = 2 A^T (A x - b)

Tensors keep their dtype and device: a CUDA tensor on the projector's device is handed to Warp
through DLPack without a copy (the projector computes in float32); a CPU tensor shares memory
with the NumPy array Warp reads.  Batches are not supported: one volume ``(nz, ny, nx)`` or one
stack ``(n_views, nv, nu)`` per call.
"""

from __future__ import annotations

import numpy as np

__all__ = ["project", "backproject"]


def _torch():
    try:
        import torch
    except ImportError:
        raise ValueError("cbct.torch_ops needs PyTorch (pip install 'robotic-cbct[torch]')") from None
    return torch


def _apply(operator, tensor, shape, what: str):
    """``operator`` (a projector or its transpose) on a tensor; the result is a tensor of the
    input's dtype and device."""
    torch = _torch()
    if tuple(tensor.shape) != tuple(shape):
        raise ValueError(f"{what}: expected shape {tuple(shape)}, got {tuple(tensor.shape)}")
    if tensor.is_cuda:
        import warp as wp

        # DLPack both ways (not wp.from_torch/wp.to_torch): the same memory, and the streams are
        # ordered, torch's work before Warp reads and Warp's before torch reads the result
        data = wp.from_dlpack(tensor.detach().to(torch.float32).contiguous())
        out = operator(data, return_device=True)
        result = torch.from_dlpack(out)
    else:
        result = torch.from_numpy(np.asarray(operator(tensor.detach().to(torch.float32).contiguous().numpy())))
    return result.to(dtype=tensor.dtype, device=tensor.device)


def _functions():
    torch = _torch()

    class Project(torch.autograd.Function):
        @staticmethod
        def forward(ctx, volume, A):
            ctx.A = A
            return _apply(A, volume, A.domain_shape, "volume")

        @staticmethod
        def backward(ctx, grad):
            return _apply(ctx.A.T, grad, ctx.A.range_shape, "gradient"), None

    class Backproject(torch.autograd.Function):
        @staticmethod
        def forward(ctx, projections, A):
            ctx.A = A
            return _apply(A.T, projections, A.range_shape, "projections")

        @staticmethod
        def backward(ctx, grad):
            return _apply(ctx.A, grad, ctx.A.domain_shape, "gradient"), None

    return Project, Backproject


_FUNCTIONS = None


def _get():
    global _FUNCTIONS
    if _FUNCTIONS is None:
        _FUNCTIONS = _functions()
    return _FUNCTIONS


def project(volume, A):
    """``A(volume)`` for a torch tensor ``(nz, ny, nx)``, differentiable (gradient ``A.T``)."""
    return _get()[0].apply(volume, A)


def backproject(projections, A):
    """``A.T(projections)`` for a torch tensor ``(n_views, nv, nu)``, differentiable (gradient ``A``)."""
    return _get()[1].apply(projections, A)
