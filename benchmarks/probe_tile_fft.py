"""Which (FFT length, block_dim) pairs Warp's tile FFT compiles and computes correctly on this
CUDA device: ``python -m benchmarks.probe_tile_fft [--json FILE]``.

The device ramp filter (``kernels.filtering.ramp_filter_kernel``) needs one power-of-two length
per detector width (>= 2 nu); this probe is how ``cbct.fdk._fft_block_dim`` was chosen."""

import argparse
import json
import subprocess
import sys
import time

import numpy as np
import warp as wp

from kernels import filtering


def probe_one(n, block_dim, device="cuda"):
    """Filter 8 random complex rows of length ``n`` with ``block_dim`` threads; compare with numpy."""
    rng = np.random.default_rng(0)
    rows = []
    for n in [n]:
        data = (rng.standard_normal((8, n)) + 1j * rng.standard_normal((8, n))).astype(np.complex64)
        response = np.abs(np.fft.fftfreq(n)).astype(np.float32)
        truth = np.fft.ifft(np.fft.fft(data, axis=1) * response, axis=1)
        kernel = filtering.ramp_filter_kernel(n)
        for block_dim in [block_dim]:
            packed = wp.array(np.stack([data.real, data.imag], axis=-1), dtype=wp.vec2f, device=device)
            resp = wp.array((response / n)[None, :], dtype=wp.float32, device=device)
            row = {"n": n, "block_dim": block_dim}
            try:
                t0 = time.perf_counter()
                wp.launch_tiled(kernel, dim=[8], inputs=[packed, resp], block_dim=block_dim, device=device)
                wp.synchronize_device(device)
                row["first_launch_s"] = time.perf_counter() - t0
                out = packed.numpy()
                got = out[..., 0] + 1j * out[..., 1]
                row["max_rel_error"] = float(np.abs(got - truth).max() / np.abs(truth).max())
                row["ok"] = bool(row["max_rel_error"] < 1e-4)
            except Exception as exc:  # noqa: BLE001 - the point is to record which ones fail
                row["ok"] = False
                row["error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
            rows.append(row)
    return rows[0]


def probe(lengths=(2048, 4096, 8192), block_dims=(64, 128, 256, 512, 1024), device="cuda"):
    """Every pair with 8 to 32 elements per thread, each in its own process (a failed tile
    build is remembered by its module)."""
    rows = []
    for n in lengths:
        for block_dim in block_dims:
            if not 8 <= n // block_dim <= 32:
                continue
            done = subprocess.run([sys.executable, "-m", "benchmarks.probe_tile_fft", "--one", str(n), str(block_dim),
                                   "--device", device], capture_output=True, text=True)
            lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
            row = json.loads(lines[-1]) if lines else {"n": n, "block_dim": block_dim, "ok": False,
                                                       "error": done.stderr.strip().splitlines()[-1:]}
            print(row, flush=True)
            rows.append(row)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the rows to this file")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--one", nargs=2, type=int, metavar=("N", "BLOCK_DIM"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    wp.config.quiet = True
    if args.one:
        print(json.dumps(probe_one(*args.one, device=args.device)), flush=True)
        sys.exit(0)
    wp.init()
    rows = probe(device=args.device)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": wp.get_device(args.device).name, "rows": rows}, fh, indent=1)
