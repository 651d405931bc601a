"""Arrays of other frameworks in, the same kind out: PyTorch, CuPy and JAX.

:func:`framework_arrays` wraps the public operators (``cbct.forward_project``,
``cbct.backproject``, ``cbct.fdk``, ``cbct.Projector`` and its transpose).  Given a torch tensor,
a CuPy array or a JAX array as the data argument:

* on a GPU, the array is handed to Warp through DLPack (``wp.from_dlpack``: no copy, not through
  the host), the operator runs on that GPU (its Warp device; a different ``device=`` is refused)
  and the result, a Warp array, goes back the same way (``wp.to_torch``, ``cupy.from_dlpack``,
  ``jax.dlpack.from_dlpack``);
* on the CPU (torch, JAX), the array is viewed as NumPy without a copy, and the NumPy result is
  wrapped as the input's kind (``torch.from_numpy``, ``jax.numpy.asarray``).

The operators compute in float32: other float dtypes are converted by the framework on the
array's own device first (that one copy stays on the device) and the result is float32.  These
calls do not record gradients; :mod:`cbct.torch_ops` has the differentiable pair.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["array_kind", "framework_arrays"]


def array_kind(x) -> str | None:
    """``"torch"``, ``"cupy"``, ``"jax"`` or None (NumPy, Warp, anything else)."""
    module = type(x).__module__ or ""
    root = module.split(".", 1)[0]
    if root == "torch" and hasattr(x, "is_cuda"):
        return "torch"
    if root == "cupy":
        return "cupy"
    if root in ("jax", "jaxlib") and hasattr(x, "__dlpack__"):
        return "jax"
    return None


def _on_gpu(x, kind: str) -> bool:
    if kind == "torch":
        return bool(x.is_cuda)
    if kind == "cupy":
        return True
    return any(d.platform == "gpu" for d in x.devices())


def _to_float32(x, kind: str):
    if kind == "torch":
        import torch

        return x.detach().to(torch.float32).contiguous()
    if kind == "cupy":
        import cupy

        return cupy.ascontiguousarray(x, dtype=cupy.float32)
    import jax.numpy as jnp

    return jnp.asarray(x, dtype=jnp.float32)


def _into(x, kind: str):
    """``(array for the operator, Warp device or None)`` without a host copy."""
    x = _to_float32(x, kind)
    if _on_gpu(x, kind):
        import warp as wp

        if kind == "torch":
            data = wp.from_torch(x)
        else:
            data = wp.from_dlpack(x)
        return data, data.device
    if kind == "torch":
        return x.numpy(), None
    return np.asarray(x), None


def _back(result, kind: str, like):
    """The operator's result (a Warp or NumPy array) as ``kind``, on ``like``'s device."""
    if isinstance(result, np.ndarray):
        if kind == "torch":
            import torch

            return torch.from_numpy(result).to(like.device)
        import jax.numpy as jnp

        return jnp.asarray(result)
    import warp as wp

    if kind == "torch":
        return wp.to_torch(result)
    if kind == "cupy":
        import cupy

        return cupy.from_dlpack(result)
    import jax.dlpack

    return jax.dlpack.from_dlpack(result)


def framework_arrays(arg_index: int = 0):
    """Decorator: the positional argument ``arg_index`` may be a torch/CuPy/JAX array; the result
    is then of the same kind (see the module docstring).  With ``out=`` the result is what the
    operator returns for ``out``."""

    def decorate(func):
        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            if len(args) <= arg_index:
                return func(*args, **kwargs)
            x = args[arg_index]
            kind = array_kind(x)
            if kind is None:
                return func(*args, **kwargs)
            data, device = _into(x, kind)
            args = (*args[:arg_index], data, *args[arg_index + 1:])
            if device is not None:
                given = kwargs.get("device")
                if given is not None:
                    import warp as wp

                    if wp.get_device(given) != device:
                        raise ValueError(f"device: {given!r}, but the {kind} array is on {device}; leave device= out "
                                         "or move the array")
                kwargs["device"] = device
                streamed = kwargs.get("out") is not None or kwargs.get("memory") is not None
                if not streamed and "return_device" in _parameters(func):
                    kwargs["return_device"] = True
            result = func(*args, **kwargs)
            if kwargs.get("out") is not None:
                return result
            return _back(result, kind, x)

        return wrapper

    return decorate


@functools.lru_cache(maxsize=None)
def _parameters(func) -> frozenset:
    import inspect

    return frozenset(inspect.signature(func).parameters)
