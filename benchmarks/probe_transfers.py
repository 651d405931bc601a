"""Where host-to-host time goes: host<->device copies of the dissertation's arrays, pageable and
pinned, beside ``cbct.fdk`` and ``forward_project`` host to host and device to device.

``python -m benchmarks.probe_transfers [--device cuda] [--size 512] [--json OUT]``

Rows: upload of the projections (360 x 374 x 1014 float32, 546 MB) and of a 512^3 volume from
a pageable numpy array (``wp.array(numpy)``) and from a pinned host array (``wp.copy``), the
downloads likewise (``.numpy()``, ``wp.copy`` into pinned), each in GB/s; then FDK and the Joseph
forward projection (512 planes, ``texture-half-quads``) both ways, so the host-to-host excess
over device-to-device can be set against the copies (ASTRA's host-to-host paths were 2.1-2.7x
faster than ours while ours were faster on the device), and the library's own staged copies
(``cbct.device.to_device`` / ``to_host``) beside the raw ones.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .timing import time_call


def _problem(size: int):
    """The dissertation's scan (360 views of 374 x 1014 at size 512; scaled down below it), its
    grid, and random projections and volume to move and reconstruct."""
    import cbct

    views, nv, nu = (360, 374, 1014) if size >= 512 else (max(8, size // 4), max(8, size // 2), size)
    angles = np.linspace(0.0, 2 * np.pi, views, endpoint=False)
    geometry = cbct.circular_geometry(angles, 647.7, 647.7 + 520.7, (0.388 * 512 / size, 0.776 * 512 / size), (nv, nu))
    grid = cbct.VolumeGrid(size, 0.5 * 512 / size)
    rng = np.random.default_rng(0)
    return geometry, grid, rng.random((views, nv, nu), dtype=np.float32), rng.random(grid.shape, dtype=np.float32)


def run(device: str = "cuda", size: int = 512) -> list[dict]:
    import warp as wp

    import cbct
    from cbct.device import init_warp, resolve_device, to_device, to_host

    init_warp()
    device = resolve_device(device)
    geometry, grid, proj, vol = _problem(size)
    rows = []
    for name, host in (("projections", proj), ("volume", vol)):
        gb = host.nbytes / 1e9
        dev = wp.empty(host.shape, dtype=wp.float32, device=device)
        pinned = wp.array(host, dtype=wp.float32, device="cpu", pinned=device != "cpu")
        cases = {
            f"upload {name}, pageable (wp.array(numpy))": lambda: wp.array(host, dtype=wp.float32, device=device),
            f"upload {name}, pinned (wp.copy)": lambda: wp.copy(dev, pinned),
            f"download {name}, pageable (.numpy())": lambda: dev.numpy(),
            f"download {name}, pinned (wp.copy)": lambda: wp.copy(pinned, dev),
            # the library's own paths: two pinned staging buffers, the host copy on several threads
            f"upload {name}, cbct.device.to_device": lambda: to_device(host, device),
            f"download {name}, cbct.device.to_host (new array)": lambda: to_host(dev),
            f"download {name}, cbct.device.to_host (into a touched out=)": lambda: to_host(dev, out=touched),
        }
        touched = np.zeros_like(host)
        for label, fn in cases.items():
            t = time_call(fn, device=device, repeat=5)
            rows.append({"name": label, "seconds": t["seconds"], "rate": gb / t["seconds"], "rate_unit": "GB/s"})
    proj_dev = wp.array(proj, dtype=wp.float32, device=device)
    vol_dev = wp.array(vol, dtype=wp.float32, device=device)
    ops = {
        "fdk host->host": lambda: cbct.fdk(proj, geometry, grid, device=device),
        "fdk device->device": lambda: cbct.fdk(proj_dev, geometry, grid, device=device, return_device=True),
        "forward joseph host->host": lambda: cbct.forward_project(vol, geometry, grid, method="joseph", n_steps=size,
                                                                  sampler="texture-half-quads" if device != "cpu"
                                                                  else "exact", device=device),
        "forward joseph device->device": lambda: cbct.forward_project(vol_dev, geometry, grid, method="joseph",
                                                                      n_steps=size, return_device=True,
                                                                      sampler="texture-half-quads" if device != "cpu"
                                                                      else "exact", device=device),
    }
    fdk_out = np.zeros(grid.shape, dtype=np.float32)
    proj_out = np.zeros(proj.shape, dtype=np.float32)
    # ASTRA's host-to-host calls write into arrays the caller allocated once; these rows do the same
    ops["fdk host->host into a preallocated out="] = lambda: cbct.fdk(proj, geometry, grid, device=device, out=fdk_out)
    # out= streams, and the streaming path has no texture sampler: this row uses half-quads
    ops["forward joseph host->host into a preallocated out= (half-quads)"] = lambda: cbct.forward_project(
        vol, geometry, grid, method="joseph", n_steps=size, sampler="half-quads" if device != "cpu" else "exact",
        device=device, out=proj_out)
    ops["fresh host volume: np.empty + first touch (page faults)"] = lambda: np.copyto(np.empty_like(vol), vol)
    ops["host volume copy into a touched array"] = lambda: np.copyto(fdk_out, vol)
    for label, fn in ops.items():
        t = time_call(fn, device=device, repeat=3)
        rows.append({"name": label, "seconds": t["seconds"]})
    return rows


def profile_host_paths(device: str = "cuda", size: int = 512, top: int = 25) -> None:
    """cProfile of one warm host-to-host FDK and forward projection: where the excess goes."""
    import cProfile
    import pstats

    import cbct
    from cbct.device import resolve_device

    device = resolve_device(device)
    geometry, grid, proj, vol = _problem(size)
    sampler = "texture-half-quads" if device != "cpu" else "exact"
    calls = {"fdk": lambda: cbct.fdk(proj, geometry, grid, device=device),
             "forward": lambda: cbct.forward_project(vol, geometry, grid, method="joseph", n_steps=size,
                                                     sampler=sampler, device=device)}
    for name, fn in calls.items():
        fn()  # warm: compiled, pools grown
        prof = cProfile.Profile()
        prof.enable()
        fn()
        prof.disable()
        print(f"== profile of one warm {name} host->host on {device}")
        pstats.Stats(prof).sort_stats("tottime").print_stats(top)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.probe_transfers", description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--size", type=int, default=512, help="volume size N (default 512: the dissertation's)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of one warm host-to-host call each")
    args = parser.parse_args(argv)
    rows = run(args.device, args.size)
    for r in rows:
        rate = f"{r['rate']:.3g} {r['rate_unit']}" if "rate" in r else ""
        print(f"{r['name']:<55} {r['seconds']:.4g} s  {rate}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows}, fh, indent=2)
    if args.profile:
        profile_host_paths(args.device, args.size)
    return 0


if __name__ == "__main__":
    sys.exit(main())
