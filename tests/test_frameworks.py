"""Arrays of other frameworks through the public operators (cbct.frameworks): the result is of
the input's kind on the input's device, equal to the NumPy/CPU result, and the kernels read the
input's own memory and write the memory that comes back (no copy, nothing through the host).

"No copy" is checked on what the kernels touch, not on the wrapping alone: every array given to
``wp.launch``/``wp.launch_tiled``/``wp.copy`` during the call is recorded with its memory range,
and every CUDA array brought to the host with ``.numpy()``.  The input's memory must be among the
launched arrays (the kernels read it in place), the result's memory must lie inside a launched
array (the kernels wrote it and it came back without a copy), and no CUDA array of the input's or
the result's shape may be copied to the host.

The CUDA tests (``-k cuda``) need a CUDA device and torch and/or CuPy; they skip without them:
    python -m pytest -q tests/test_frameworks.py tests/test_torch_ops.py -k cuda
"""

from __future__ import annotations

import numpy as np
import pytest

import cbct
from cbct import Projector, VolumeGrid, circular_geometry
from cbct.device import cuda_available, init_warp
from cbct.frameworks import array_kind

OPERATORS = ("forward_project", "backproject", "fdk", "Projector", "Projector.T")


def _problem():
    # the volume (6, 7, 8) and the projections (10, 9, 11) have shapes no other array of the
    # operators has, so a host copy of either is recognised by its shape
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 10, endpoint=False), 40.0, 70.0, 1.5, (9, 11))
    return geometry, VolumeGrid((6, 7, 8), 1.0)


def _input(name, geometry, grid, seed=0):
    rng = np.random.default_rng(seed)
    shape = grid.shape if name in ("forward_project", "Projector") else (geometry.n_views, *geometry.shape)
    return rng.random(shape).astype(np.float32)


def _apply(name, data, geometry, grid, device=None):
    """The operator ``name`` on ``data``; ``device`` None lets the array choose it."""
    kw = {} if device is None else {"device": device}
    if name == "forward_project":
        return cbct.forward_project(data, geometry, grid, **kw)
    if name == "backproject":
        return cbct.backproject(data, geometry, grid, **kw)
    if name == "fdk":
        return cbct.fdk(data, geometry, grid, **kw)
    A = Projector(geometry, grid, method="joseph", **kw)
    return A(data) if name == "Projector" else A.T(data)


class _Accesses:
    """What the Warp kernels touch while active: the (device, start, end) memory range of every
    array passed to ``wp.launch``, ``wp.launch_tiled`` or ``wp.copy``, and the shape of every CUDA
    array copied to the host (``.numpy()``, or ``wp.copy`` into host memory)."""

    def __init__(self, monkeypatch):
        import importlib

        fdk_module = importlib.import_module("cbct.fdk")  # cbct.fdk is the function
        wp = self.wp = init_warp()
        self.ranges: list[tuple[str, int, int]] = []
        self.to_host: list[tuple[int, ...]] = []
        self.host_filtered: list[np.ndarray] = []
        for name in ("launch", "launch_tiled", "copy"):
            monkeypatch.setattr(wp, name, self._spy(getattr(wp, name)))
        numpy = wp.array.numpy

        def to_numpy(arr):
            if arr.device.is_cuda:
                self.to_host.append(tuple(arr.shape))
            return numpy(arr)

        monkeypatch.setattr(wp.array, "numpy", to_numpy)
        # FDK on the CPU filters on the host (scipy.fft) and the kernels read the filtered views,
        # a new array by nature: there, what must be the input's memory is what the filter reads
        for name in ("_filter_chunk", "_filter_bordered"):
            monkeypatch.setattr(fdk_module, name, self._filter_spy(getattr(fdk_module, name)))

    def _filter_spy(self, real):
        def spy(views, *args, **kwargs):
            self.host_filtered.append(views)
            return real(views, *args, **kwargs)

        return spy

    def filtered_in_place(self, host: np.ndarray) -> bool:
        """The host filter read views of ``host``'s own memory."""
        return bool(self.host_filtered) and all(np.shares_memory(v, host) for v in self.host_filtered)

    def _record(self, values):
        for v in values:
            if isinstance(v, (list, tuple)):
                self._record(v)
            elif isinstance(v, self.wp.array) and v.ptr is not None:
                n = v.size * self.wp.types.type_size_in_bytes(v.dtype)
                self.ranges.append((str(v.device), int(v.ptr), int(v.ptr) + n))

    def _spy(self, real):
        def spy(*args, **kwargs):
            self._record(args)
            self._record(kwargs.values())
            if real is self.wp.copy and len(args) >= 2:  # a download through cbct.device.to_host's staging
                dest, src = args[0], args[1]
                if src.device.is_cuda and not dest.device.is_cuda:
                    self.to_host.append(tuple(src.shape))
            return real(*args, **kwargs)

        return spy

    def cpu_input_in_place(self, name: str, host: np.ndarray) -> bool:
        """On the CPU: the kernels (for FDK, its host filter) read ``host``'s own memory."""
        if name == "fdk":
            return self.filtered_in_place(host)
        return self.read_in_place("cpu", host.ctypes.data, host.nbytes)

    def read_in_place(self, device: str, ptr: int, nbytes: int) -> bool:
        """A launched array overlaps ``[ptr, ptr + nbytes)`` on ``device``."""
        return any(d == device and a < ptr + nbytes and ptr < b for d, a, b in self.ranges)

    def written_in_place(self, device: str, ptr: int, nbytes: int) -> bool:
        """``[ptr, ptr + nbytes)`` lies inside one launched array on ``device``."""
        return any(d == device and a <= ptr and ptr + nbytes <= b for d, a, b in self.ranges)


def _reference(name, host, geometry, grid):
    return _apply(name, host, geometry, grid, device="cpu")


# -- a plain DLPack producer on the CPU ------------------------------------------------------------

class _DLPackOnly:
    """A minimal array type of no known framework: it only exposes DLPack (as a library's own
    arrays would), over a NumPy array's memory."""

    def __init__(self, array):
        self._array = array
        self.exports = 0

    def __dlpack__(self, **kwargs):
        self.exports += 1
        return self._array.__dlpack__(**kwargs)

    def __dlpack_device__(self):
        return self._array.__dlpack_device__()


@pytest.mark.parametrize("name", OPERATORS)
def test_a_dlpack_object_on_the_cpu_is_read_in_place(name, monkeypatch):
    geometry, grid = _problem()
    host = _input(name, geometry, grid)
    ref = _reference(name, host, geometry, grid)
    obj = _DLPackOnly(host)
    accesses = _Accesses(monkeypatch)
    got = _apply(name, obj, geometry, grid, device="cpu")
    assert obj.exports == 1
    # no framework to return to: a NumPy array (which exposes DLPack) on the same device
    assert type(got) is np.ndarray and got.dtype == np.float32
    np.testing.assert_array_equal(got, ref)
    assert accesses.cpu_input_in_place(name, host), "the kernels read a copy of the input"


def test_a_dlpack_object_on_an_unsupported_device_is_refused():
    class Elsewhere(_DLPackOnly):
        def __dlpack_device__(self):
            return (14, 0)  # kDLOneAPI

    geometry, grid = _problem()
    with pytest.raises(ValueError, match="DLPack device type 14"):
        cbct.forward_project(Elsewhere(_input("forward_project", geometry, grid)), geometry, grid, device="cpu")


# -- JAX on the CPU ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", OPERATORS)
def test_jax_cpu_arrays_in_jax_arrays_out(name, monkeypatch):
    jax = pytest.importorskip("jax")
    jnp = pytest.importorskip("jax.numpy")
    geometry, grid = _problem()
    host = _input(name, geometry, grid)
    ref = _reference(name, host, geometry, grid)
    x = jax.device_put(host, jax.devices("cpu")[0])  # a JAX with CUDA would put jnp.asarray on the GPU
    accesses = _Accesses(monkeypatch)
    got = _apply(name, x, geometry, grid, device="cpu")
    assert isinstance(got, jax.Array) and got.dtype == jnp.float32
    assert got.devices() == x.devices()
    np.testing.assert_array_equal(np.asarray(got), ref)
    assert accesses.cpu_input_in_place(name, np.from_dlpack(x)), "the kernels read a copy of the input"


def test_jax_float64_is_converted_to_float32():
    jax = pytest.importorskip("jax")
    geometry, grid = _problem()
    host = _input("forward_project", geometry, grid)
    enable_x64 = jax.enable_x64 if hasattr(jax, "enable_x64") else pytest.importorskip("jax.experimental").enable_x64
    with enable_x64(True):
        x = jax.device_put(host.astype(np.float64), jax.devices("cpu")[0])
        assert x.dtype == np.float64
        got = cbct.forward_project(x, geometry, grid, device="cpu")
    assert got.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(got), _reference("forward_project", host, geometry, grid))


# -- CUDA: torch tensors and CuPy arrays ------------------------------------------------------------

class _Torch:
    def __init__(self):
        self.torch = pytest.importorskip("torch")
        if not self.torch.cuda.is_available():
            pytest.skip("no CUDA device for torch")

    def to_device(self, host):
        return self.torch.from_numpy(host).to("cuda")

    def is_kind(self, x):
        return isinstance(x, self.torch.Tensor)

    def to_host(self, x):
        return x.cpu().numpy()

    def device(self, x):
        return f"cuda:{x.device.index or 0}"

    def ptr(self, x):
        return x.data_ptr()


class _CuPy:
    def __init__(self):
        self.cupy = pytest.importorskip("cupy")
        try:
            n = self.cupy.cuda.runtime.getDeviceCount()
        except Exception:  # CuPy without a driver raises its own CUDA errors
            n = 0
        if n == 0:
            pytest.skip("no CUDA device for CuPy")

    def to_device(self, host):
        return self.cupy.asarray(host)

    def is_kind(self, x):
        return isinstance(x, self.cupy.ndarray)

    def to_host(self, x):
        return self.cupy.asnumpy(x)

    def device(self, x):
        return f"cuda:{x.device.id}"

    def ptr(self, x):
        return x.data.ptr


def _framework(kind):
    if not cuda_available():
        pytest.skip("no CUDA device for Warp")
    return _Torch() if kind == "torch" else _CuPy()


@pytest.mark.parametrize("name", OPERATORS)
@pytest.mark.parametrize("kind", ["torch", "cupy"])
def test_cuda_arrays_stay_on_their_gpu_without_a_copy(kind, name, monkeypatch):
    fw = _framework(kind)
    geometry, grid = _problem()
    host = _input(name, geometry, grid)
    ref = _reference(name, host, geometry, grid)
    x = fw.to_device(host)
    accesses = _Accesses(monkeypatch)
    got = _apply(name, x, geometry, grid)
    monkeypatch.undo()
    assert fw.is_kind(got) and fw.device(got) == fw.device(x)
    assert fw.to_host(got).dtype == np.float32 and tuple(got.shape) == ref.shape
    np.testing.assert_allclose(fw.to_host(got), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())
    device = fw.device(x)
    assert accesses.read_in_place(device, fw.ptr(x), host.nbytes), "the kernels read a copy of the input"
    assert accesses.written_in_place(device, fw.ptr(got), ref.nbytes), "the result is a copy of what the kernels wrote"
    assert host.shape not in accesses.to_host and ref.shape not in accesses.to_host, accesses.to_host


@pytest.mark.parametrize("kind", ["torch", "cupy"])
def test_cuda_float64_is_converted_on_the_gpu(kind, monkeypatch):
    fw = _framework(kind)
    geometry, grid = _problem()
    host = _input("forward_project", geometry, grid)
    x = fw.to_device(host.astype(np.float64))
    accesses = _Accesses(monkeypatch)
    got = cbct.forward_project(x, geometry, grid)
    monkeypatch.undo()
    assert fw.is_kind(got) and fw.to_host(got).dtype == np.float32 and fw.device(got) == fw.device(x)
    assert host.shape not in accesses.to_host
    ref = _reference("forward_project", host, geometry, grid)
    np.testing.assert_allclose(fw.to_host(got), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())


@pytest.mark.parametrize("kind", ["torch", "cupy"])
def test_cuda_arrays_refuse_another_device(kind):
    fw = _framework(kind)
    geometry, grid = _problem()
    x = fw.to_device(_input("forward_project", geometry, grid))
    with pytest.raises(ValueError, match="device: 'cpu', but the"):
        cbct.forward_project(x, geometry, grid, device="cpu")
    for operator in (Projector(geometry, grid, device="cpu"), Projector(geometry, grid, device="cpu").T):
        with pytest.raises(ValueError, match="but Projector runs on cpu; make it with device='cuda:0'"):
            operator(x if operator.domain_shape == grid.shape else fw.to_device(_input("fdk", geometry, grid)))


# -- the device branch of cbct.frameworks run on the CPU device -------------------------------------

@pytest.mark.parametrize("name", OPERATORS)
@pytest.mark.parametrize("kind", ["torch", "dlpack"])
def test_the_warp_device_branch_runs_on_the_cpu_device(kind, name, monkeypatch):
    """What a GPU array takes (``wp.from_dlpack``, the operator told the array's Warp device and
    asked for a Warp result, ``torch.from_dlpack`` back), with the CPU as the device: the
    wrapper's device handling runs here too, not only on a GPU machine."""
    from cbct import frameworks

    geometry, grid = _problem()
    host = _input(name, geometry, grid)
    ref = _reference(name, host, geometry, grid)
    if kind == "torch":
        torch = pytest.importorskip("torch")
        x = torch.from_numpy(host)
    else:
        x = _DLPackOnly(host)
    monkeypatch.setattr(frameworks, "_gpu_ordinal", lambda array, kind: 0)  # "on a device"
    accesses = _Accesses(monkeypatch)
    # a Projector is made for one device (on a GPU machine the GPU by default): here the CPU
    got = _apply(name, x, geometry, grid, device="cpu" if name.startswith("Projector") else None)
    monkeypatch.undo()
    wp = init_warp()
    if kind == "torch":
        assert isinstance(got, torch.Tensor) and got.device.type == "cpu"
        ptr, values = got.data_ptr(), got.numpy()
    else:
        assert isinstance(got, wp.array) and str(got.device) == "cpu"  # exposes DLPack on its device
        ptr, values = got.ptr, got.numpy()
    np.testing.assert_array_equal(values, ref)
    assert accesses.cpu_input_in_place(name, host), "the kernels read a copy of the input"
    assert accesses.written_in_place("cpu", ptr, ref.nbytes), "the result is a copy of what the kernels wrote"


class _InterfaceOnly:
    """An array that speaks only ``__cuda_array_interface__`` (as Numba's or PyCUDA's device
    arrays): no DLPack, no framework module cbct knows."""

    def __init__(self, desc, owner=None):
        self._desc, self._owner = desc, owner

    @property
    def __cuda_array_interface__(self):
        return self._desc


@pytest.mark.parametrize("desc, message", [
    ({"shape": (4, 5), "typestr": "<f8", "data": (1 << 20, False), "version": 3},
     r"array: expected float32 \('<f4'\) in its __cuda_array_interface__, got '<f8'"),
    ({"shape": (4, 5), "typestr": "<f4", "strides": (4, 16), "data": (1 << 20, False), "version": 3},
     r"array: expected a C-contiguous __cuda_array_interface__ \(strides \(20, 4\) or None\), got strides \(4, 16\)"),
    ({"shape": (4, 5), "typestr": "<f4", "data": (1 << 20, False), "mask": object(), "version": 3},
     r"array: a masked __cuda_array_interface__ is not supported"),
])
def test_interface_only_arrays_are_checked_before_any_gpu_work(desc, message):
    geometry, grid = _problem()
    assert array_kind(_InterfaceOnly(desc)) == "cai"
    with pytest.raises(ValueError, match="^" + message):
        cbct.forward_project(_InterfaceOnly(desc), geometry, grid)


@pytest.mark.skipif(cuda_available(), reason="checks the message of a machine without a GPU")
def test_interface_only_array_without_a_gpu_says_so():
    geometry, grid = _problem()
    desc = {"shape": grid.shape, "typestr": "<f4", "data": (1 << 20, False), "version": 3}
    with pytest.raises(ValueError, match=r"^array: it has a __cuda_array_interface__, but Warp sees no CUDA GPU"):
        cbct.forward_project(_InterfaceOnly(desc), geometry, grid)


@pytest.mark.parametrize("name", OPERATORS)
def test_cuda_interface_only_arrays_are_read_in_place(name, monkeypatch):
    fw = _framework("cupy")
    geometry, grid = _problem()
    host = _input(name, geometry, grid)
    ref = _reference(name, host, geometry, grid)
    x = fw.to_device(host)
    wrapped = _InterfaceOnly(x.__cuda_array_interface__, owner=x)  # CuPy's v3 interface names its stream
    accesses = _Accesses(monkeypatch)
    got = _apply(name, wrapped, geometry, grid)
    monkeypatch.undo()
    wp = init_warp()
    assert isinstance(got, wp.array) and str(got.device) == fw.device(x) and tuple(got.shape) == ref.shape
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())
    assert accesses.read_in_place(fw.device(x), fw.ptr(x), host.nbytes), "the kernels read a copy of the input"
    assert host.shape not in accesses.to_host, accesses.to_host


@pytest.mark.parametrize("name", OPERATORS)
def test_cuda_jax_arrays_stay_on_their_gpu_without_a_copy(name, monkeypatch):
    jax = pytest.importorskip("jax")
    if not cuda_available():
        pytest.skip("no CUDA device for Warp")
    try:
        gpu = jax.devices("gpu")[0]
    except RuntimeError:
        pytest.skip("this JAX has no GPU back end")
    geometry, grid = _problem()
    host = _input(name, geometry, grid)
    ref = _reference(name, host, geometry, grid)
    x = jax.device_put(host, gpu)
    accesses = _Accesses(monkeypatch)
    got = _apply(name, x, geometry, grid)
    monkeypatch.undo()
    assert isinstance(got, jax.Array) and got.devices() == x.devices() and got.dtype == np.float32
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())
    device = f"cuda:{gpu.id}"
    assert accesses.read_in_place(device, x.unsafe_buffer_pointer(), host.nbytes), "the kernels read a copy of the input"
    assert accesses.written_in_place(device, got.unsafe_buffer_pointer(), ref.nbytes), \
        "the result is a copy of what the kernels wrote"
    assert host.shape not in accesses.to_host and ref.shape not in accesses.to_host, accesses.to_host
