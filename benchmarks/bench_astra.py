"""ASTRA Toolbox (``astra-toolbox``) on the same card, same process, same data, same geometry.

The problem: the dissertation's reference scan (chapter 5 Methods): a 512^3 volume of 0.5 mm voxels, 360 views on a
circle, detector 1014 x 374 of 0.388 x 0.776 mm, SID 647.7 mm, isocentre to detector 520.7 mm;
ASTRA gets the geometry as ``cone_vec`` rows from :meth:`cbct.Geometry.to_cone_vec`.  The
volume is the voxelised 3D modified Shepp-Logan phantom (200 mm field), the projections for FDK
its exact analytic line integrals (``phantoms``), so both FDK volumes are compared with the
phantom and both forward projections with the analytic line integrals.

Contenders, each timed host to host (numpy in, numpy out; ASTRA's uploads and downloads
included) and device to device (arrays already on the GPU; ASTRA reads and writes our Warp
arrays in place through DLPack, ``astra.data3d.link``):

* forward projection: ASTRA ``FP3D_CUDA`` (``cuda3d`` projector: one sample per voxel plane
  along each ray's dominant axis, bilinear in the plane, from a texture) against ours with the
  Joseph projector at one plane per voxel (``n_steps=512``, ASTRA's sampling class), at 2048
  planes (the dissertation's steps) and on the voxel-centre planes (``n_steps="voxel-centres"``,
  ASTRA's own rule), the fastest sampler (``texture-half-quads``) and the exact one;
* backprojection: ASTRA ``BP3D_CUDA`` (voxel-driven, bilinear from a texture) against our
  voxel-driven FDK backprojection kernels on the same (unfiltered) views: ``half`` (float16
  quads) and ``columns`` (float32 quads on CUDA).  The two differ in their per-voxel weights
  (ours ``1/w^2``, the FDK weight); the work is the same, one bilinear sample per voxel and view;
* FDK: ASTRA ``FDK_CUDA`` (its own cuFFT ramp filter, Ram-Lak) against ``cbct.fdk`` (default
  ``columns`` and ``half``).

Agreement rows: ASTRA's forward projection against ours (relative L2 over all rays), each
forward projection against the analytic line integrals, each FDK volume against the phantom
inside the central field of view (``cbct.metrics.fov_mask``, 2 pixels inside the detector
edge) and against each other.

Conventions are not assumed: a small anisotropic problem (56 x 48 x 40 voxels of 1 mm, shifted origin,
two pixel pitches) is first projected by ASTRA and by our Joseph projector at one plane per voxel;
the rows ``convention/...`` give their relative difference, the best-fit scale, and the same
for the mirrored layouts, so a wrong axis would show as a mirrored layout matching better (it
is reported, and the full-size rows then stop).  Layouts: ASTRA's projections are
``(det_rows, n_views, det_cols)`` (ours ``(n_views, nv, nu)``), its volume ``(z, y, x)`` like
ours, and ``create_vol_geom(rows=ny, cols=nx, slices=nz, minx, maxx, miny, maxy, minz, maxz)``.
Host-to-host ASTRA rows take and give ASTRA's layout (the transposition is left out: an ASTRA
user holds that layout).

Without ``astra`` (or without its CUDA build or a CUDA device) every row is skipped with a
note.  Getting ASTRA's wheel onto the GPU host: ``benchmarks/NOTES-astra.md``.
"""

from __future__ import annotations

import numpy as np

from .timing import synchronize, time_call

PROBLEM = dict(size=512, views=360, detector=(374, 1014), pitch=(0.388, 0.776), sid=647.7, sdd=647.7 + 520.7,
               voxel=0.5, phantom_fov_mm=200.0, planes=(512, 2048))
QUICK = dict(size=64, views=60, detector=(48, 128), pitch=(3.104, 6.208), sid=647.7, sdd=647.7 + 520.7,
             voxel=4.0, phantom_fov_mm=200.0, planes=(64, 256))


def astra_status():
    """``(astra module, None)``, or ``(None, why it cannot run)``."""
    try:
        import astra
        import astra.experimental  # noqa: F401  (a submodule: not loaded by "import astra")
    except ImportError as exc:
        return None, f"astra-toolbox not installed ({exc}); see benchmarks/NOTES-astra.md"
    except OSError as exc:  # its CUDA libraries could not be loaded
        return None, f"astra-toolbox could not load its libraries ({exc}); see benchmarks/NOTES-astra.md"
    if not astra.use_cuda():
        return None, f"astra-toolbox {astra.__version__} sees no CUDA GPU (its 3D algorithms are CUDA-only)"
    return astra, None


def astra_vol_geom(astra, grid):
    """ASTRA's volume geometry for ``grid``: rows along y, columns along x, slices along z, with
    the window of the voxels' outer faces in mm (so line integrals come out in mm)."""
    nz, ny, nx = grid.shape
    size = np.asarray(grid.voxel_size_mm, dtype=np.float64)
    low = np.asarray(grid.origin_mm, dtype=np.float64) - size / 2
    high = low + size * np.array([nx, ny, nz])
    return astra.create_vol_geom(ny, nx, nz, low[0], high[0], low[1], high[1], low[2], high[2])


def astra_proj_geom(astra, geometry):
    """ASTRA ``cone_vec`` projection geometry: the rows of :meth:`Geometry.to_cone_vec`."""
    nv, nu = geometry.shape
    return astra.create_proj_geom("cone_vec", nv, nu, geometry.to_cone_vec())


def to_astra_projections(projections: np.ndarray) -> np.ndarray:
    """Ours ``(n_views, nv, nu)`` -> ASTRA's ``(nv, n_views, nu)``, contiguous float32."""
    return np.ascontiguousarray(np.asarray(projections, dtype=np.float32).transpose(1, 0, 2))


def from_astra_projections(sinogram: np.ndarray) -> np.ndarray:
    """ASTRA's ``(nv, n_views, nu)`` -> ours ``(n_views, nv, nu)``."""
    return np.ascontiguousarray(np.asarray(sinogram).transpose(1, 0, 2))


class AstraOps:
    """ASTRA's FP3D / BP3D / FDK on one geometry, on numpy arrays (host: ASTRA uploads and
    downloads) or on linked device arrays (any DLPack array on the GPU, Warp's included)."""

    def __init__(self, astra, geometry, grid):
        self.astra = astra
        self.vol_geom = astra_vol_geom(astra, grid)
        self.proj_geom = astra_proj_geom(astra, geometry)
        self.projector = astra.create_projector("cuda3d", self.proj_geom, self.vol_geom)
        self._links: dict = {}

    def _link(self, kind: str, geom, array):
        """Link ``array`` (numpy, or a device array) into ASTRA without a copy: through DLPack,
        else (a Warp array) through ``astra.data3d.GPULink`` (pointer, x, y, z, row pitch in bytes)."""
        d3 = self.astra.data3d
        try:
            return d3.link(kind, geom, array)
        except Exception:
            if isinstance(array, np.ndarray) or not hasattr(array, "ptr"):
                raise
            nz, ny, nx = array.shape
            return d3.link(kind, geom, d3.GPULink(array.ptr, nx, ny, nz, nx * 4))

    def _ids(self, volume, sinogram):
        key = (id(volume), id(sinogram))
        if key not in self._links:  # linking is cheap, but keep one pair per array pair
            self._links[key] = (self._link("-vol", self.vol_geom, volume), self._link("-sino", self.proj_geom, sinogram),
                                volume, sinogram)
        return self._links[key][:2]

    @staticmethod
    def _settle(*arrays):
        """Wait for Warp's queued work on device arrays before ASTRA reads or writes them (Warp
        runs on its own stream, ASTRA on its own)."""
        for a in arrays:
            if not isinstance(a, np.ndarray) and hasattr(a, "device"):
                import warp as wp

                wp.synchronize_device(a.device)
                return

    def fp(self, volume, sinogram):
        """``sinogram[:] = FP(volume)`` (ASTRA layouts)."""
        self._settle(volume, sinogram)
        vid, pid = self._ids(volume, sinogram)
        self.astra.experimental.do_composite_FP(self.projector, [vid], [pid])

    def bp(self, sinogram, volume):
        """``volume[:] = BP(sinogram)``."""
        self._settle(volume, sinogram)
        vid, pid = self._ids(volume, sinogram)
        self.astra.experimental.do_composite_BP(self.projector, [vid], [pid])

    def fdk(self, sinogram, volume):
        """``volume[:] = FDK_CUDA(sinogram)`` with the Ram-Lak filter, full scan."""
        self._settle(volume, sinogram)
        vid, pid = self._ids(volume, sinogram)
        cfg = self.astra.astra_dict("FDK_CUDA")
        cfg["ReconstructionDataId"] = vid
        cfg["ProjectionDataId"] = pid
        cfg["option"] = {"ShortScan": False, "FilterType": "ram-lak"}
        alg = self.astra.algorithm.create(cfg)
        try:
            self.astra.algorithm.run(alg)
        finally:
            self.astra.algorithm.delete(alg)

    def close(self):
        for vid, pid, *_ in self._links.values():
            self.astra.data3d.delete([vid, pid])
        self._links.clear()
        self.astra.projector3d.delete(self.projector)


def _rel(a: np.ndarray, b: np.ndarray, mask=None) -> float:
    """``||a - b|| / ||b||`` (over ``mask`` where given), in float64."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if mask is not None:
        a, b = a[mask], b[mask]
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _fit(a: np.ndarray, b: np.ndarray) -> float:
    """The scale ``s`` minimising ``||s a - b||``."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    return float(a @ b / (a @ a))


def _problem(p: dict):
    import cbct

    angles = np.linspace(0.0, 2 * np.pi, p["views"], endpoint=False)
    geometry = cbct.circular_geometry(angles, p["sid"], p["sdd"], p["pitch"], p["detector"])
    return geometry, cbct.VolumeGrid(p["size"], p["voxel"])


def convention_rows(astra, device: str) -> tuple[list[dict], bool]:
    """Check ASTRA's geometry and layout conversion numerically on a small anisotropic problem.

    Returns the rows and whether the direct conversion matched (relative difference below 2%
    at a scale within 2% of 1, and better than every mirrored layout)."""
    import cbct

    grid = cbct.VolumeGrid((40, 48, 56), 1.0, origin_mm=(-24.0, -27.0, -16.5))
    angles = np.linspace(0.3, 0.3 + 2 * np.pi, 24, endpoint=False)
    geometry = cbct.circular_geometry(angles, 150.0, 260.0, (1.2, 1.0), (52, 70))
    # an asymmetric object: two off-centre Gaussian blobs of different widths
    x, y, z = grid.axes_mm()
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    volume = (np.exp(-((X - 8) ** 2 + (Y + 5) ** 2 + (Z - 4) ** 2) / 40.0)
              + 0.5 * np.exp(-((X + 6) ** 2 + (Y - 9) ** 2 + (Z + 3) ** 2) / 15.0)).astype(np.float32)
    ours = cbct.forward_project(volume, geometry, grid, method="joseph", n_steps=max(grid.shape), device=device)
    ops = AstraOps(astra, geometry, grid)
    label = "56x48x40 (shifted), 24 views of 70x52"
    rows = []
    try:
        variants = {"direct": volume, "volume x mirrored": volume[:, :, ::-1], "volume y mirrored": volume[:, ::-1, :],
                    "volume z mirrored": volume[::-1, :, :]}
        results = {}
        for name, vol in variants.items():
            vol = np.ascontiguousarray(vol)
            sino = np.zeros((geometry.nv, geometry.n_views, geometry.nu), dtype=np.float32)
            ops.fp(vol, sino)
            results[name] = from_astra_projections(sino)
        errors = {}
        for name, theirs in results.items():
            scale = _fit(theirs, ours)
            errors[name] = (_rel(scale * theirs, ours), scale)
            rows.append({"name": f"convention/forward ASTRA ({name}) vs ours joseph-exact (1 plane per voxel)",
                         "size": label, "seconds": None, "rate": errors[name][0], "rate_unit": "rel. L2 diff",
                         "note": f"after the best scale {scale:.5g} (1 = line integrals in the same units)"})
        # adjointness of ASTRA's pair and the shape of its backprojection weights
        rng = np.random.default_rng(1)
        y = rng.random((geometry.n_views, *geometry.shape), dtype=np.float32)
        bp = np.zeros(grid.shape, dtype=np.float32)
        ops.bp(to_astra_projections(y), bp)
        lhs = float(np.vdot(results["direct"].astype(np.float64), y))
        rhs = float(np.vdot(volume.astype(np.float64), bp))
        rows.append({"name": "convention/ASTRA <FP x, y> / <x, BP y>", "size": label, "seconds": None,
                     "rate": lhs / rhs, "rate_unit": "ratio", "note": "1 = BP3D_CUDA is FP3D_CUDA's transpose"})
        ours_bp = cbct.backproject(y, geometry, grid, method="joseph", n_steps=max(grid.shape), device=device)
        fdk_bp = cbct.fdk_backproject(y, geometry, grid, view_weights=1.0, device=device)
        for name, ref in (("ours joseph transpose", ours_bp), ("ours voxel-driven 1/w^2", fdk_bp)):
            scale = _fit(bp, ref)
            rows.append({"name": f"convention/backprojection ASTRA vs {name}", "size": label, "seconds": None,
                         "rate": _rel(scale * bp, ref), "rate_unit": "rel. L2 diff",
                         "note": f"after the best scale {scale:.5g}"})
        direct_err, direct_scale = errors["direct"]
        ok = (direct_err < 0.02 and abs(direct_scale - 1) < 0.02
              and all(direct_err < e for n, (e, _) in errors.items() if n != "direct"))
    finally:
        ops.close()
    return rows, ok


def run(quick: bool = False, device=None) -> list[dict]:
    from cbct.device import resolve_device

    device = resolve_device(device)
    astra, why = astra_status()
    if astra is None or not str(device).startswith("cuda"):
        note = why or f"ASTRA's 3D algorithms run on CUDA only (device {device})"
        return [{"name": "astra (FP3D_CUDA, BP3D_CUDA, FDK_CUDA)", "seconds": None, "skipped": True, "note": note}]
    version = getattr(astra, "__version__", "?")
    try:
        rows, ok = convention_rows(astra, device)
    except Exception as exc:
        import traceback

        traceback.print_exc()
        rows, ok = [{"name": "convention (failed)", "seconds": None, "error": f"{type(exc).__name__}: {exc}"}], False
    if not ok:  # still timed: the work is the same, but the agreement rows then mean little
        rows.append({"name": "convention/WARNING", "seconds": None, "rate": None,
                     "note": "the direct conversion did not match ASTRA best (rows above): agreement rows below are "
                             "not comparisons of the same function"})
    rows += _compare(astra, version, QUICK if quick else PROBLEM, device, repeat=2 if quick else 5)
    return rows


def _compare(astra, version: str, p: dict, device: str, repeat: int) -> list[dict]:
    import warp as wp

    import cbct
    import phantoms
    from cbct.metrics import fov_mask

    geometry, grid = _problem(p)
    label = f"{p['size']}^3 x {p['views']} x {p['detector'][1]}x{p['detector'][0]}"
    nviews, (nv, nu) = geometry.n_views, geometry.shape
    updates = grid.n_voxels * nviews
    rays = nviews * nv * nu
    phantom = phantoms.shepp_logan_3d(p["phantom_fov_mm"])
    truth = phantom.voxelize(grid, device=device)
    exact = phantom.line_integrals(geometry, device=device)  # (n_views, nv, nu), analytic
    mask = fov_mask(grid, geometry, margin_px=2.0)
    ops = AstraOps(astra, geometry, grid)
    rows: list[dict] = []
    base = {"size": label, "device": device}

    def add(name, t, rate_of, unit, **extra):
        rows.append({"name": name, **base, "seconds": t["seconds"], "min_seconds": t["min"], "runs": t["runs"],
                     "rate": rate_of / t["seconds"] / 1e9, "rate_unit": unit, **extra})
        return t["seconds"]

    astra_tag = f"astra {version}"
    timed = {}

    def time_astra(op: str, section: str, call, host_args, device_args, rate_of, unit):
        """ASTRA's ``op`` ("fp" or "bp") timed from host arrays and from device arrays."""
        for where, label, args in (("h2h", "host->host", host_args), ("d2d", "device->device", device_args)):
            timed[f"astra {op} {where}"] = add(f"{section}/ASTRA {op.upper()}3D_CUDA {label} ({astra_tag})",
                                               time_call(lambda args=args: call(*args), device=device, repeat=repeat),
                                               rate_of, unit)

    def failed(section: str, exc: Exception):
        import traceback

        traceback.print_exc()
        rows.append({"name": f"{section} (failed)", **base, "seconds": None, "error": f"{type(exc).__name__}: {exc}"})

    proj_host = np.ascontiguousarray(exact, dtype=np.float32)
    sino_host = to_astra_projections(proj_host)
    try:
        # ---------------- forward projection ----------------
        vol_host = np.ascontiguousarray(truth, dtype=np.float32)
        vol_dev = wp.array(vol_host, dtype=wp.float32, device=device)
        fp_host = np.zeros((nv, nviews, nu), dtype=np.float32)
        sino_dev = wp.zeros((nv, nviews, nu), dtype=wp.float32, device=device)
        time_astra("fp", "forward", ops.fp, (vol_host, fp_host), (vol_dev, sino_dev), rays, "G rays/s")
        astra_fp = from_astra_projections(sino_dev.numpy())
        ours_fp = {}
        # equal steps over the support at one plane per voxel and at the dissertation's 2048, and
        # the voxel-centre planes (ASTRA's own rule: benchmarks/probe_joseph_planes.py)
        for planes in (*p["planes"], "voxel-centres"):
            for sampler in ("texture-half-quads", "exact"):
                key = f"joseph-{sampler} ({planes} planes)"

                def once(sampler=sampler, planes=planes, key=key):
                    ours_fp[key] = cbct.forward_project(vol_dev, geometry, grid, method="joseph", n_steps=planes,
                                                        sampler=sampler, device=device, return_device=True)

                timed[key] = add(f"forward/ours {key} device->device", time_call(once, device=device, repeat=repeat),
                                 rays, "G rays/s")
                ours_fp[key] = ours_fp[key].numpy()
            t = time_call(lambda planes=planes: cbct.forward_project(vol_host, geometry, grid, method="joseph",
                                                                     n_steps=planes, sampler="texture-half-quads",
                                                                     device=device),
                          device=device, repeat=max(2, repeat // 2))
            timed[f"h2h {planes}"] = add(f"forward/ours joseph-texture-half-quads ({planes} planes) host->host", t,
                                         rays, "G rays/s")
        one = p["planes"][0]
        for name, (a, b) in {
            f"ASTRA FP3D vs ours joseph-exact ({one} planes)": (astra_fp, ours_fp[f"joseph-exact ({one} planes)"]),
            f"ours joseph-texture-half-quads ({one} planes) vs ours joseph-exact ({one} planes)":
                (ours_fp[f"joseph-texture-half-quads ({one} planes)"], ours_fp[f"joseph-exact ({one} planes)"]),
        }.items():
            rows.append({"name": f"forward agreement/{name}", **base, "seconds": None, "rate": _rel(a, b),
                         "rate_unit": "rel. L2 diff"})
        rows.append({"name": "forward accuracy/ASTRA FP3D vs analytic line integrals", **base, "seconds": None,
                     "rate": _rel(astra_fp, exact), "rate_unit": "rel. L2 error",
                     "note": "voxelised phantom projected, against the analytic phantom's line integrals"})
        for key, out in ours_fp.items():
            rows.append({"name": f"forward accuracy/ours {key} vs analytic line integrals", **base, "seconds": None,
                         "rate": _rel(out, exact), "rate_unit": "rel. L2 error"})
        rows.append({"name": "forward agreement/ASTRA FP3D vs ours joseph-exact (voxel-centres planes)", **base,
                     "seconds": None, "rate": _rel(astra_fp, ours_fp["joseph-exact (voxel-centres planes)"]),
                     "rate_unit": "rel. L2 diff"})
        for key, ref, what in ((f"joseph-texture-half-quads ({one} planes)", "astra fp d2d", "device->device"),
                               (f"joseph-texture-half-quads ({p['planes'][1]} planes)", "astra fp d2d",
                                "device->device"),
                               ("joseph-texture-half-quads (voxel-centres planes)", "astra fp d2d", "device->device"),
                               ("h2h voxel-centres", "astra fp h2h", "host->host"),
                               (f"h2h {one}", "astra fp h2h", "host->host")):
            label = key if key.startswith("joseph") else f"joseph-texture-half-quads ({key[4:]} planes)"
            rows.append({"name": f"speed/ASTRA FP3D time over ours {label}, {what}", **base, "seconds": None,
                         "rate": timed[ref] / timed[key], "rate_unit": "x"})
        ours_fp = astra_fp = sino_dev = fp_host = vol_dev = None  # free the device arrays
    except Exception as exc:
        failed("forward", exc)
    proj_dev = wp.array(proj_host, dtype=wp.float32, device=device)
    try:
        # ---------------- backprojection (unfiltered views, the same work per voxel and view) --------
        sino_dev = wp.array(sino_host, dtype=wp.float32, device=device)
        bp_host = np.zeros(grid.shape, dtype=np.float32)
        bp_dev = wp.zeros(grid.shape, dtype=wp.float32, device=device)
        time_astra("bp", "backprojection", ops.bp, (sino_host, bp_host), (sino_dev, bp_dev), updates, "GUPS")
        for kernel in ("half", "columns"):
            timed[f"bp {kernel}"] = add(
                f"backprojection/ours fdk_backproject ({kernel}) device->device",
                time_call(lambda kernel=kernel: cbct.fdk_backproject(proj_dev, geometry, grid, view_weights=1.0,
                                                                     device=device, return_device=True,
                                                                     backprojector=kernel),
                          device=device, repeat=repeat), updates, "GUPS")
        timed["bp h2h"] = add("backprojection/ours fdk_backproject (half) host->host",
                              time_call(lambda: cbct.fdk_backproject(proj_host, geometry, grid, view_weights=1.0,
                                                                     device=device, backprojector="half"),
                                        device=device, repeat=max(2, repeat // 2)), updates, "GUPS")
        for key, ref, label in (("bp half", "astra bp d2d", "fdk_backproject (half), device->device"),
                                ("bp columns", "astra bp d2d", "fdk_backproject (columns), device->device"),
                                ("bp h2h", "astra bp h2h", "fdk_backproject (half), host->host")):
            rows.append({"name": f"speed/ASTRA BP3D time over ours {label}", **base, "seconds": None,
                         "rate": timed[ref] / timed[key], "rate_unit": "x"})
        bp_dev = bp_host = sino_dev = None  # free the device arrays
    except Exception as exc:
        failed("backprojection", exc)
    try:
        # ---------------- FDK ----------------
        fdk_host = np.zeros(grid.shape, dtype=np.float32)
        fdk_dev = wp.zeros(grid.shape, dtype=wp.float32, device=device)
        scratch = wp.zeros((nv, nviews, nu), dtype=wp.float32, device=device)
        sino_dev = wp.array(sino_host, dtype=wp.float32, device=device)

        def astra_fdk_d2d():
            # a fresh copy of the views each time (0.55 GB device copy, ~0.3 ms), in case FDK_CUDA
            # filters linked data in place
            wp.copy(scratch, sino_dev)
            ops.fdk(scratch, fdk_dev)

        timed["astra fdk h2h"] = add(f"fdk/ASTRA FDK_CUDA host->host ({astra_tag})",
                                     time_call(lambda: ops.fdk(sino_host, fdk_host), device=device, repeat=repeat),
                                     updates, "GUPS")
        timed["astra fdk d2d"] = add(f"fdk/ASTRA FDK_CUDA device->device ({astra_tag})",
                                     time_call(astra_fdk_d2d, device=device, repeat=repeat), updates, "GUPS")
        astra_vol = fdk_dev.numpy()
        ours_vol = {}
        for kernel in ("columns", "half"):
            def once(kernel=kernel):
                ours_vol[kernel] = cbct.fdk(proj_dev, geometry, grid, device=device, return_device=True,
                                            backprojector=kernel)

            timed[f"fdk {kernel}"] = add(f"fdk/ours cbct.fdk ({kernel}) device->device",
                                         time_call(once, device=device, repeat=repeat), updates, "GUPS")
            ours_vol[kernel] = ours_vol[kernel].numpy()
        timed["fdk h2h"] = add("fdk/ours cbct.fdk (columns) host->host",
                               time_call(lambda: cbct.fdk(proj_host, geometry, grid, device=device), device=device,
                                         repeat=max(2, repeat // 2)), updates, "GUPS")
        synchronize(device)
        scale = _fit(astra_vol[mask], truth[mask])
        rows.append({"name": "fdk accuracy/ASTRA FDK_CUDA vs phantom (central FOV)", **base, "seconds": None,
                     "rate": _rel(astra_vol, truth, mask), "rate_unit": "rel. L2 error",
                     "note": f"best-fit scale {scale:.4g} (1 = same units)"})
        for kernel, vol in ours_vol.items():
            scale = _fit(vol[mask], truth[mask])
            rows.append({"name": f"fdk accuracy/ours ({kernel}) vs phantom (central FOV)", **base, "seconds": None,
                         "rate": _rel(vol, truth, mask), "rate_unit": "rel. L2 error",
                         "note": f"best-fit scale {scale:.4g}"})
        rows.append({"name": "fdk agreement/ours (columns) vs ASTRA FDK_CUDA (central FOV)", **base, "seconds": None,
                     "rate": _rel(ours_vol["columns"], astra_vol, mask), "rate_unit": "rel. L2 diff"})
        for key, ref, label in (("fdk columns", "astra fdk d2d", "cbct.fdk (columns), device->device"),
                                ("fdk half", "astra fdk d2d", "cbct.fdk (half), device->device"),
                                ("fdk h2h", "astra fdk h2h", "cbct.fdk (columns), host->host")):
            rows.append({"name": f"speed/ASTRA FDK time over ours {label}", **base, "seconds": None,
                         "rate": timed[ref] / timed[key], "rate_unit": "x"})
    except Exception as exc:
        failed("fdk", exc)
    finally:
        ops.close()
    return rows


if __name__ == "__main__":
    import sys

    from .__main__ import main as _main

    sys.exit(_main(["--only", "astra", *sys.argv[1:]]))
