"""Probe: how fast the texture unit filters 3-D and 2-D fetches on this card.

The forward projector's 2048-step target (the dissertation's step count) hinges on whether a trilinear fetch costs
the texture unit two bilinear passes: if a 3-D fetch whose z lies on a texel centre (z weight
0), or a 2-D bilinear fetch, runs at twice the trilinear rate, a Joseph-type projector on a
volume upsampled along the dominant axis (every sample on a plane) would beat the ray-marcher.
Each case walks 8 M threads 512 steps through a 512^3 (or 8192 x 8192 2-D) texture along nearly
the same direction from neighbouring starts, as rays from neighbouring pixels do, and reports
G fetches/s (median of 5 after a warm-up).

    python -m benchmarks.probe_texture_rate [--device cuda] [--json OUT] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

STEPS = 512
ROWS, COLS = 2048, 4096


@wp.kernel
def walk_3d(tex: wp.Texture3D, step: wp.vec3, z_centred: int, n: int, out: wp.array2d(dtype=float)):
    j, i = wp.tid()
    y = 6.0 + float(i % 1100) * 0.43
    z = 6.0 + float(j % 1100) * 0.43
    if z_centred != 0:
        z = wp.floor(z) + 0.5
    p = wp.vec3(4.3, y, z)
    acc = float(0.0)
    for m in range(n):
        acc += wp.texture_sample(tex, p, dtype=float)
        p = p + step
    out[j, i] = acc


@wp.kernel
def walk_2d(tex: wp.Texture2D, step: wp.vec2, n: int, out: wp.array2d(dtype=float)):
    j, i = wp.tid()
    p = wp.vec2(6.0 + float(i % 1100) * 0.43 + float(j % 16) * 500.0, 6.0 + float(j // 16) * 57.0)
    acc = float(0.0)
    for m in range(n):
        acc += wp.texture_sample(tex, p, dtype=float)
        p = p + step
    out[j, i] = acc


def _time(fn, device, repeat=5):
    fn()
    wp.synchronize_device(device)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(device: str = "cuda", quick: bool = False) -> list[dict]:
    """``quick``: a few threads and steps on small textures (a smoke test for the CPU)."""
    wp.init()
    rng = np.random.default_rng(0)
    rows_, cols, steps, size, image = (8, 16, 4, 64, 512) if quick else (ROWS, COLS, STEPS, 512, 8192)
    out = wp.zeros((rows_, cols), dtype=float, device=device)
    samples = rows_ * cols * steps
    rows = []
    linear = dict(filter_mode=wp.TextureFilterMode.LINEAR, address_mode=wp.TextureAddressMode.BORDER,
                  normalized_coords=False, device=device)
    vol = rng.random((size, size, size), dtype=np.float32)
    step3 = wp.vec3(0.95, 0.013, 0.0)  # along x, drifting in y; z constant (so "centred" stays centred)
    for dtype in ("float32", "float16"):
        data = wp.array(vol if dtype == "float32" else vol.astype(np.float16), device=device)
        tex = wp.Texture3D(data, **linear)
        for centred in (0, 1):
            t = _time(lambda: wp.launch(walk_3d, dim=(rows_, cols), inputs=[tex, step3, centred, steps, out],
                                        device=device), device)
            rows.append({"name": f"texture 3-D {dtype}, z {'on texel centres' if centred else 'fractional'}",
                         "seconds": t, "rate": samples / t / 1e9, "rate_unit": "G fetches/s"})
        tex = data = None  # release (not del: the lambdas above read tex)
    img = rng.random((image, image), dtype=np.float32)
    for dtype in ("float32", "float16"):
        data = wp.array(img if dtype == "float32" else img.astype(np.float16), device=device)
        tex = wp.Texture2D(data, **linear)
        t = _time(lambda: wp.launch(walk_2d, dim=(rows_, cols), inputs=[tex, wp.vec2(0.95, 0.013), steps, out],
                                    device=device), device)
        rows.append({"name": f"texture 2-D {dtype}", "seconds": t, "rate": samples / t / 1e9,
                     "rate_unit": "G fetches/s"})
        tex = data = None  # release (not del: the lambdas above read tex)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--json", default=None)
    parser.add_argument("--quick", action="store_true", help="a smoke test (tiny sizes)")
    args = parser.parse_args(argv)
    rows = run(args.device, args.quick)
    for row in rows:
        print(f"{row['name']:<45} {row['seconds'] * 1e3:9.2f} ms {row['rate']:9.1f} {row['rate_unit']}")
    if args.json:
        device = wp.get_device(args.device)
        with open(args.json, "w") as f:
            json.dump({"device": device.name, "warp": wp.config.version, "date": time.strftime("%Y-%m-%d"),
                       "steps": STEPS, "threads": ROWS * COLS, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
