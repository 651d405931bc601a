"""Arrays of other frameworks in, the same kind out: PyTorch, CuPy, JAX and any DLPack producer.

:func:`framework_arrays` wraps the public operators (``cbct.forward_project``,
``cbct.backproject``, ``cbct.fdk``, ``cbct.Projector`` and its transpose).  Given a torch tensor,
a CuPy array, a JAX array or another object with ``__dlpack__``/``__dlpack_device__`` as the data
argument:

* on a GPU, the array is handed to Warp through DLPack (``wp.from_dlpack``: the Warp array wraps
  the input's device memory, no copy, nothing through the host), the operator runs on that GPU
  (its Warp device; a different ``device=``, or a :class:`cbct.Projector` made for another
  device, is refused) and the result, a Warp array written by the kernels, goes back the same
  way (``torch.from_dlpack``, ``cupy.from_dlpack``, ``jax.dlpack.from_dlpack``).  DLPack in both
  directions also orders the work: the producer's stream is made to wait before Warp reads, and
  the consumer's stream waits for Warp's before it reads the result;
* on the CPU, the array is viewed as NumPy through DLPack (``np.from_dlpack``, no copy) and the
  NumPy result is wrapped as the input's kind (``torch.from_numpy`` shares it, ``jax.numpy``
  copies it once in host memory).

An object that is none of the three (say, a library's own array type exposing DLPack) gets back
an array that exposes DLPack on the same device: a NumPy array on the CPU, a ``wp.array`` (which
has ``__dlpack__`` and ``__cuda_array_interface__``) on a GPU.  An object with only
``__cuda_array_interface__`` (version 2 or 3: Numba's device arrays, PyCUDA's, a library's own)
is wrapped the same way, without a copy (``wp.array`` on its pointer, the GPU found from the
pointer by the CUDA driver); it must be C-contiguous float32, and when it names a ``stream`` the
device is synchronised before Warp reads it (the interface gives no event to wait on).

The operators compute in float32: torch, CuPy and JAX arrays of other float dtypes are converted
by their framework on the array's own device first (that one copy stays on the device) and the
result is float32; a GPU DLPack object of another dtype is refused (there is no framework to
convert it on the device).  These calls do not record gradients; :mod:`cbct.torch_ops` has the
differentiable pair.
"""

from __future__ import annotations

import functools

import numpy as np

from .device import init_warp

__all__ = ["array_kind", "framework_arrays"]

# DLPack device types (dlpack.h): CUDA and CUDA managed memory are GPU memory Warp can wrap
_DL_CPU, _DL_CUDA, _DL_CUDA_MANAGED = 1, 2, 13


def array_kind(x) -> str | None:
    """``"torch"``, ``"cupy"``, ``"jax"``, ``"dlpack"`` (another object with ``__dlpack__`` and
    ``__dlpack_device__``), ``"cai"`` (one with only ``__cuda_array_interface__``) or None (NumPy,
    Warp, anything else: the operator takes it as is)."""
    if isinstance(x, np.ndarray):
        return None
    module = type(x).__module__ or ""
    root = module.split(".", 1)[0]
    if root == "torch" and hasattr(x, "is_cuda"):
        return "torch"
    if root == "cupy":
        return "cupy"
    if root in ("jax", "jaxlib") and hasattr(x, "__dlpack__"):
        return "jax"
    if root == "warp":
        return None
    if hasattr(x, "__dlpack__") and hasattr(x, "__dlpack_device__"):
        return "dlpack"
    if hasattr(x, "__cuda_array_interface__"):
        return "cai"
    return None


def _gpu_ordinal(x, kind: str) -> int | None:
    """The CUDA device index the array lives on, None for host memory."""
    if kind == "torch":
        return (x.device.index or 0) if x.is_cuda else None
    if kind == "cupy":
        return int(x.device.id)
    device_type, device_id = x.__dlpack_device__()
    if int(device_type) in (_DL_CUDA, _DL_CUDA_MANAGED):
        return int(device_id)
    if int(device_type) != _DL_CPU:
        raise ValueError(f"array: DLPack device type {int(device_type)} (neither the CPU nor a CUDA GPU) is not "
                         "supported; copy the array to the CPU or a CUDA device")
    return None


def _to_float32(x, kind: str):
    """``x`` as a C-contiguous float32 array of its own kind, converted on its own device."""
    if kind == "torch":
        import torch

        return x.detach().to(torch.float32).contiguous()
    if kind == "cupy":
        import cupy

        return cupy.ascontiguousarray(x, dtype=cupy.float32)
    if kind == "jax":
        import jax.numpy as jnp

        return jnp.asarray(x, dtype=jnp.float32)
    return x  # a plain DLPack object: converted by the operator on the CPU, refused on a GPU


def _cuda_pointer_ordinal(ptr: int) -> int:
    """The CUDA device that owns ``ptr`` (the driver's ``cuPointerGetAttribute``)."""
    import ctypes
    import sys

    driver = ctypes.CDLL("nvcuda.dll" if sys.platform == "win32" else "libcuda.so.1")
    ordinal = ctypes.c_int(-1)
    device_ordinal_attribute = 9  # CU_POINTER_ATTRIBUTE_DEVICE_ORDINAL
    rc = driver.cuPointerGetAttribute(ctypes.byref(ordinal), device_ordinal_attribute, ctypes.c_uint64(ptr))
    if rc != 0 or ordinal.value < 0:
        raise ValueError(f"array: its __cuda_array_interface__ pointer {ptr:#x} is not CUDA memory "
                         f"(cuPointerGetAttribute returned {rc})")
    return int(ordinal.value)


def _from_cuda_array_interface(x):
    """A ``wp.array`` on the memory an object describes with ``__cuda_array_interface__``."""
    desc = x.__cuda_array_interface__
    shape = tuple(int(n) for n in desc.get("shape", ()))
    typestr = desc.get("typestr", "?")
    try:
        dtype = np.dtype(typestr)
    except TypeError:
        dtype = None
    if dtype is None or dtype != np.dtype("<f4"):
        raise ValueError(f"array: expected float32 ('<f4') in its __cuda_array_interface__, got {typestr!r}; "
                         "convert it on its device first")
    strides = desc.get("strides")
    c_strides = tuple(int(np.prod(shape[k + 1:], dtype=np.int64)) * 4 for k in range(len(shape)))
    if strides is not None and tuple(int(b) for b in strides) != c_strides and int(np.prod(shape)) > 1:
        raise ValueError(f"array: expected a C-contiguous __cuda_array_interface__ (strides {c_strides} or None), "
                         f"got strides {tuple(strides)}")
    if desc.get("mask") is not None:
        raise ValueError("array: a masked __cuda_array_interface__ is not supported")
    wp = init_warp()
    if wp.get_cuda_device_count() == 0:
        raise ValueError("array: it has a __cuda_array_interface__, but Warp sees no CUDA GPU")
    ptr = int(desc["data"][0])
    device = wp.get_device(f"cuda:{_cuda_pointer_ordinal(ptr)}")
    if desc.get("stream") is not None:
        wp.synchronize_device(device)  # the producer's work on its stream is done before Warp reads
    data = wp.array(ptr=ptr, dtype=wp.float32, shape=shape, device=device)  # no copy, not owned
    data._ref = x  # keeps the producer's allocation alive while Warp uses it (as wp.array does)
    return data


def _into(x, kind: str):
    """``(array for the operator, Warp device or None)`` without a host copy: a ``wp.array``
    wrapping the input's GPU memory, or a NumPy view of its host memory."""
    if kind == "cai":
        data = _from_cuda_array_interface(x)
        return data, data.device
    x = _to_float32(x, kind)
    if _gpu_ordinal(x, kind) is not None:
        wp = init_warp()
        data = wp.from_dlpack(x)  # shares the memory; the producer's stream is ordered before Warp's
        if data.dtype != wp.float32:
            raise ValueError(f"array: expected float32 on the GPU, got a {data.dtype.__name__} "
                             f"{type(x).__name__}; convert it on its device first")
        return data, data.device
    return np.from_dlpack(x), None


def _back(result, kind: str, like, device):
    """The operator's result (a Warp or NumPy array) as ``kind``, on ``like``'s device."""
    if isinstance(result, np.ndarray):  # CPU input, or a GPU input whose operator returned host memory
        if kind == "torch":
            import torch

            return torch.from_numpy(result).to(like.device)
        if kind == "cupy":
            import cupy

            with cupy.cuda.Device(device.ordinal):
                return cupy.asarray(result)
        if kind == "jax":
            import jax
            import jax.numpy as jnp

            return jax.device_put(jnp.asarray(result), next(iter(like.devices())))
        if device is not None:
            wp = init_warp()
            return wp.array(result, dtype=wp.float32, device=device)
        return result
    if kind == "torch":
        import torch

        return torch.from_dlpack(result)
    if kind == "cupy":
        import cupy

        return cupy.from_dlpack(result)
    if kind == "jax":
        import jax.dlpack

        return jax.dlpack.from_dlpack(result)
    return result  # a wp.array: it exposes __dlpack__ and __cuda_array_interface__


def _owner_device(owner):
    """The device a bound operator (a :class:`cbct.Projector` or its transpose) was made for."""
    device = getattr(owner, "device", None)
    if device is None:
        device = getattr(getattr(owner, "of", None), "device", None)
    return device


def framework_arrays(arg_index: int = 0):
    """Decorator: the positional argument ``arg_index`` may be a torch/CuPy/JAX/DLPack array; the
    result is then of the same kind (see the module docstring).  With ``out=`` the result is what
    the operator returns for ``out``."""

    def decorate(func):
        parameters = _parameters(func)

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
                wp = init_warp()
                if "device" in parameters:
                    given = kwargs.get("device")
                    if given is not None and wp.get_device(given) != device:
                        raise ValueError(f"device: {given!r}, but the {kind} array is on {device}; leave device= out "
                                         "or move the array")
                    kwargs["device"] = device
                else:  # a method of an operator made for one device
                    fixed = _owner_device(args[0]) if args else None
                    if fixed is not None and wp.get_device(fixed) != device:
                        owner = type(getattr(args[0], "of", args[0])).__name__  # A.T is A's transpose
                        raise ValueError(f"array: the {kind} array is on {device}, but {owner} runs "
                                         f"on {fixed}; make it with device={str(device)!r} or move the array")
                streamed = kwargs.get("out") is not None or kwargs.get("memory") is not None
                if not streamed and "return_device" in parameters:
                    kwargs["return_device"] = True
            result = func(*args, **kwargs)
            if kwargs.get("out") is not None:
                return result
            return _back(result, kind, x, device)

        return wrapper

    return decorate


def _parameters(func) -> frozenset:
    import inspect

    return frozenset(inspect.signature(func).parameters)
