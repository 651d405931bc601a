"""Where a Joseph projector puts its planes, and what that does to its accuracy (issue 28).

``python -m benchmarks.probe_joseph_planes [--size 64] [--views 36] [--json OUT]``

On the H200 at 512^3 ASTRA's ``FP3D_CUDA`` was 2.4 % (relative) closer to the analytic line
integrals of the 3-D Shepp-Logan phantom than our Joseph projector at one plane per voxel
(relative L2 error 1.139 % against 1.166 %; ours at 2048 planes 1.174 %).  ASTRA samples each ray
on the voxel-CENTRE planes of its dominant axis (n planes for n voxels, bilinear in the plane,
each sample weighted by one voxel's step along the ray; ``cuda/3d/cone_fp.cu``), ours takes
``n_steps`` equal steps over the interpolant's support (n + 1 voxel widths), one trilinear sample
on each step's middle plane, so at ``n_steps = n`` our planes drift from the voxel edges (the
volume's ends) to the voxel centres (its middle) and back.

This probe puts the two rules side by side on the CPU at small sizes with the dissertation's
proportions (voxel 256 mm / n, a 200 mm phantom, SID 647.7 mm, SDD 1168.4 mm, a detector of the
dissertation's physical size with ``round(1014 n / 512) x round(374 n / 512)`` pixels), the same
phantom, voxelisation and analytic line integrals as ``benchmarks/bench_astra.py``.

Rules compared, each as the relative L2 error against the analytic line integrals over every
ray:

* ``centre planes, axis per ray``: an independent numpy implementation of Joseph on the
  voxel-centre planes of each ray's dominant axis (:func:`plane_projection`, planes ``k = 0 ..
  n - 1`` in centre-index units, bilinear in the plane, zero outside the voxels' centres blended
  to zero over the half voxel beyond them, i.e. the zero-bordered texture ASTRA reads);
* ``centre planes, axis per view``: the same with ASTRA's axis choice (one axis per view, that
  of the ray to the detector centre, ``ConeFP_Array_internal``);
* ``edge planes``: the same numpy code with the planes half a voxel off the centres (``n + 1``
  planes on the voxel faces, the most blur a plane placement can add);
* ``ours joseph-exact n_steps = n, n + 1, 2n, 4n``: ``cbct.forward_project(method="joseph")``
  (Warp, CPU);
* ``numpy replica of ours (n planes)``: :func:`plane_projection` with our plane positions, a
  check of the numpy code's geometry against the Warp kernel (they must agree to float32
  rounding);
* ``ours siddon``: exact intersection lengths with the voxel-constant volume.

A second check: on rays exactly parallel to the x axis (one pixel per view) the centre-plane rule
and ours at ``n_steps = n + 1`` both integrate the trilinear interpolant exactly (it is piecewise
linear along the ray with its nodes on the centre planes; the centre rule is the trapezoid rule
on those nodes, ours at ``n + 1`` the midpoint rule on steps that each lie within one linear
piece), so they must agree to float32 rounding.

Results (2-core CPU, 64^3 / 128^3 / 256^3) and what they say about ASTRA's margin: the section
"Joseph plane placement" of ``benchmarks/NOTES-gpu.md``; the rows in
``benchmarks/runs/cpu-2core-probe-joseph-planes-*.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from scipy import ndimage

SID_MM = 647.7
SDD_MM = 647.7 + 520.7
DETECTOR_MM = (1014 * 0.388, 374 * 0.776)  # (width along u, height along v)
VOLUME_MM = 256.0  # 512 voxels of 0.5 mm
PHANTOM_FOV_MM = 200.0


def problem(size: int, views: int):
    """Geometry and grid of the dissertation's scan scaled to ``size`` voxels a side."""
    import cbct

    nu = max(8, int(round(1014 * size / 512)))
    nv = max(8, int(round(374 * size / 512)))
    angles = np.linspace(0.0, 2 * np.pi, views, endpoint=False)
    geometry = cbct.circular_geometry(angles, SID_MM, SDD_MM, (DETECTOR_MM[0] / nu, DETECTOR_MM[1] / nv), (nv, nu))
    return geometry, cbct.VolumeGrid(size, VOLUME_MM / size)


def _rays(geometry, grid):
    """Every ray's source and pixel centre in continuous voxel indices (x, y, z; voxel centres
    at integers), ``(n_views, nv, nu, 3)`` each, and the rays' world directions (source to pixel, mm)."""
    nv, nu = geometry.shape
    i = np.arange(nu) - (nu - 1) / 2.0
    j = np.arange(nv) - (nv - 1) / 2.0
    pixels = (geometry.detector[:, None, None, :] + i[None, None, :, None] * geometry.u[:, None, None, :]
              + j[None, :, None, None] * geometry.v[:, None, None, :])
    source = np.broadcast_to(geometry.source[:, None, None, :], pixels.shape)
    origin = np.asarray(grid.origin_mm)
    size = np.asarray(grid.voxel_size_mm)
    return (source - origin) / size, (pixels - origin) / size, pixels - source


def plane_projection(volume, geometry, grid, planes, *, axis_per_view: bool = False) -> np.ndarray:
    """Line integrals ``(n_views, nv, nu)`` (float64, mm x value) by a sum over planes of each
    ray's dominant axis: ``sum_m f(p_m) * h * voxel_A * |d| / |d_A|``, ``p_m`` where the ray meets
    plane ``m``, ``f`` the trilinear interpolant of the voxels (zero-bordered: it falls to zero
    over the half voxel beyond the outer centres), ``h`` the plane spacing in voxels.

    ``planes(n)`` gives, for an axis of ``n`` voxels, ``(positions, h)``: the plane positions in
    centre-index units (voxel centres at ``0 .. n - 1``).  Integer positions make every sample
    bilinear in its plane (Joseph on voxel-centre planes).  ``axis_per_view``: one axis per view
    (the dominant axis of the ray to the detector centre, as ASTRA's cone FP), else per ray (the
    largest direction component in voxel units, ties to the lower axis, as ours).

    Vectorised over rays; the loops run over axes and planes only."""
    vol = np.asarray(volume, dtype=np.float64)
    start, end, direction_mm = _rays(geometry, grid)
    d = end - start  # ray s + t d, t in [0, 1] from source to pixel, index units
    if axis_per_view:
        centre = geometry.detector - geometry.source
        view_axis = np.argmax(np.abs(centre / np.asarray(grid.voxel_size_mm)), axis=1)
        axis = np.broadcast_to(view_axis[:, None, None], d.shape[:3])
    else:
        axis = np.argmax(np.abs(d), axis=-1)  # argmax takes the first of ties: the lower axis
    shape_xyz = (grid.nx, grid.ny, grid.nz)
    out = np.zeros(d.shape[:3], dtype=np.float64)
    for a in range(3):
        sel = axis == a
        if not sel.any():
            continue
        s, dd = start[sel], d[sel]
        length_mm = np.linalg.norm(direction_mm[sel], axis=1)
        positions, h = planes(shape_xyz[a])
        weight = h * grid.voxel_size_mm[a] * length_mm / np.abs(direction_mm[sel][:, a])
        acc = np.zeros(len(s))
        for c in positions:
            t = (c - s[:, a]) / dd[:, a]
            p = s + t[:, None] * dd  # (x, y, z) indices; p[:, a] == c
            acc += ndimage.map_coordinates(vol, [p[:, 2], p[:, 1], p[:, 0]], order=1, mode="grid-constant",
                                           cval=0.0, prefilter=False)
        out[sel] = acc * weight
    return out


def centre_planes(n: int):
    """Joseph's voxel-centre planes: ``0 .. n - 1``, one voxel apart."""
    return np.arange(n, dtype=np.float64), 1.0


def edge_planes(n: int):
    """The voxel faces ``-0.5 .. n - 0.5`` (n + 1 planes), one voxel apart."""
    return np.arange(n + 1, dtype=np.float64) - 0.5, 1.0


def our_planes(n_steps: int):
    """Ours (``kernels.joseph_projection.plane_walk``): ``n_steps`` equal steps over the support
    ``[-1, n]`` (centre-index units), a plane at each step's middle."""
    def planes(n: int):
        h = (n + 1) / n_steps
        return -1.0 + (np.arange(n_steps) + 0.5) * h, h
    return planes


def _rel(a, b) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def axis_aligned_check(volume, grid, device: str) -> dict:
    """Centre planes (numpy) against ours at ``n_steps = n + 1`` (Warp) on 200 rays exactly along
    +x at random (y, z): both are the exact integral of the trilinear interpolant there."""
    import cbct

    rng = np.random.default_rng(7)
    lo, hi = grid.bounds_mm
    n = 200
    yz = rng.uniform(lo[1:] * 0.9, hi[1:] * 0.9, size=(n, 2))
    source = np.column_stack([np.full(n, -2.0 * hi[0]), yz])
    detector = np.column_stack([np.full(n, 2.0 * hi[0]), yz])
    geometry = cbct.Geometry.from_vectors(source, detector, np.tile([0.0, 1.0, 0.0], (n, 1)),
                                          np.tile([0.0, 0.0, 1.0], (n, 1)), (1, 1))
    mine = plane_projection(volume, geometry, grid, centre_planes)
    ours = cbct.forward_project(volume, geometry, grid, method="joseph", n_steps=grid.nx + 1, device=device)
    return {"name": "check/axis-aligned rays: centre planes (numpy) vs ours joseph n_steps=n+1 (Warp)",
            "rate": _rel(mine, ours), "rate_unit": "rel. L2 diff", "note": f"{n} rays along +x; must be ~1e-7"}


def run(size: int = 64, views: int = 36, device: str = "cpu", replica: bool = True, edge: bool = True) -> list[dict]:
    import cbct
    import phantoms

    geometry, grid = problem(size, views)
    label = f"{size}^3 x {views} x {geometry.nu}x{geometry.nv}"
    phantom = phantoms.shepp_logan_3d(PHANTOM_FOV_MM)
    volume = phantom.voxelize(grid, device=device)
    exact = phantom.line_integrals(geometry, device=device).astype(np.float64)
    n = size
    rows: list[dict] = []
    results: dict[str, np.ndarray] = {}

    def add(name, compute, note=None):
        t0 = time.perf_counter()
        results[name] = np.asarray(compute(), dtype=np.float64)
        rows.append({"name": f"accuracy/{name} vs analytic line integrals", "size": label, "device": device,
                     "rate": _rel(results[name], exact), "rate_unit": "rel. L2 error",
                     "seconds": time.perf_counter() - t0, **({"note": note} if note else {})})

    add("centre planes, axis per ray (numpy)", lambda: plane_projection(volume, geometry, grid, centre_planes),
        f"{n} planes, Joseph on voxel centres")
    add("centre planes, axis per view (numpy, ASTRA's rule)",
        lambda: plane_projection(volume, geometry, grid, centre_planes, axis_per_view=True))
    if edge:
        add("edge planes, axis per ray (numpy)", lambda: plane_projection(volume, geometry, grid, edge_planes),
            f"{n + 1} planes on the voxel faces")
    for steps in (n, n + 1, 2 * n, 4 * n):
        add(f"ours joseph-exact n_steps={steps}",
            lambda steps=steps: cbct.forward_project(volume, geometry, grid, method="joseph", n_steps=steps,
                                                     device=device))
    add("ours joseph-exact n_steps=voxel-centres",
        lambda: cbct.forward_project(volume, geometry, grid, method="joseph", n_steps="voxel-centres", device=device),
        "the library's centre-plane rule (Warp)")
    add("ours siddon", lambda: cbct.forward_project(volume, geometry, grid, method="siddon", device=device))
    if replica:
        add(f"numpy replica of ours (n_steps={n})", lambda: plane_projection(volume, geometry, grid, our_planes(n)))
        rows.append({"name": f"check/numpy replica of ours vs ours joseph-exact n_steps={n} (Warp)", "size": label,
                     "rate": _rel(results[f"numpy replica of ours (n_steps={n})"],
                                  results[f"ours joseph-exact n_steps={n}"]),
                     "rate_unit": "rel. L2 diff", "note": "same rule, two implementations: must be ~1e-7"})
    rows.append({"name": "check/centre planes, axis per ray (numpy) vs ours joseph-exact n_steps=voxel-centres (Warp)",
                 "size": label, "rate": _rel(results["centre planes, axis per ray (numpy)"],
                                             results["ours joseph-exact n_steps=voxel-centres"]),
                 "rate_unit": "rel. L2 diff", "note": "same rule, two implementations: must be ~1e-7"})
    rows.append({**axis_aligned_check(volume, grid, device), "size": f"{size}^3"})
    centre = "centre planes, axis per ray (numpy)"
    for other, note in ((f"ours joseph-exact n_steps={n}", "ASTRA vs ours at 512^3 on the H200: 9.4e-4"),
                        ("centre planes, axis per view (numpy, ASTRA's rule)", "the axis choice alone")):
        rows.append({"name": f"agreement/{centre} vs {other}", "size": label,
                     "rate": _rel(results[centre], results[other]), "rate_unit": "rel. L2 diff", "note": note})
    err = {r["name"]: r["rate"] for r in rows if r["name"].startswith("accuracy/")}
    ours_n = err[f"accuracy/ours joseph-exact n_steps={n} vs analytic line integrals"]
    for name in (centre, "centre planes, axis per view (numpy, ASTRA's rule)"):
        mine = err[f"accuracy/{name} vs analytic line integrals"]
        rows.append({"name": f"gain/{name} over ours n_steps={n}", "size": label, "rate": 1.0 - mine / ours_n,
                     "rate_unit": "relative", "note": "1 - error(centre) / error(ours); ASTRA at 512^3: 2.3 %"})
    return rows


def _table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        rate = r.get("rate")
        value = f"{rate * 100:9.4f} %" if r.get("rate_unit") in ("rel. L2 error", "relative") else f"{rate:11.3e}"
        secs = f"{r['seconds']:7.2f} s" if r.get("seconds") is not None else " " * 9
        lines.append(f"{value}  {secs}  {r['name']}" + (f"  ({r['note']})" if r.get("note") else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.probe_joseph_planes",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=64, help="voxels a side (default 64; 128 takes a few minutes)")
    parser.add_argument("--views", type=int, default=36, help="views on the circle (default 36)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-replica", action="store_true", help="skip the numpy replica of ours (saves time)")
    parser.add_argument("--no-edge", action="store_true", help="skip the edge-plane rule (saves time)")
    parser.add_argument("--json", default=None, help="write the rows here as JSON")
    args = parser.parse_args(argv)
    if args.size < 8 or args.size > 1024:
        print(f"--size: expected 8 to 1024 voxels, got {args.size}", file=sys.stderr)
        return 2
    if args.views < 1:
        print(f"--views: expected at least 1, got {args.views}", file=sys.stderr)
        return 2
    rows = run(args.size, args.views, args.device, replica=not args.no_replica, edge=not args.no_edge)
    print(_table(rows))
    if args.json:
        from cbct.atomic import atomic_write

        with atomic_write(args.json, "w") as f:
            f.write(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
