"""30 salient views against 30 on an arc and the full 360-view circle: imaging time and image quality.

The dissertation's chapter 4 chain, end to end, on two phantoms (the 3D Shepp-Logan phantom and
a cube-like phantom: a cube turned 25 degrees about the patient axis, with a cavity and a dense
insert):

* **views**: (a) 30 views chosen from a rough prior (the phantom at half resolution) by
  ``planning.salient_views`` (edge points, Hough clusters, views tangent to the dominant edges),
  among the directions both robots reach; (b) 30 chosen by the Tuy-coverage alternative
  (``method="tuy"``), same candidates; (c) 30 evenly spaced on the 200-degree arc the robots
  reach (beta = -190 .. 10 deg about the patient axis z); (d) the full circle, 360 views, 1 deg apart;
* **imaging time**: both robots' IK, branches and order by ``planning.plan_poses`` (exact, open
  path: the robots start at the first view and stop at the last; moves only, stationary
  exposures not counted), with the solver's proven lower bound; for the full circle the robots
  reach only part of it, and the time is that of the reachable views in angle order along that arc
  (best IK branches for that order);
* **image quality**: exact line integrals (analytic ellipsoids / boxes, not the voxel model),
  reconstructed by SIRT (100 iterations, x >= 0) and FISTA-TV (30 iterations) for the 30-view
  sets, FDK (Ram-Lak) for the full circle; r on the centre slice, RMS and relative error e against
  the voxelised phantom inside a sphere of radius 95 mm every view sees.

    python examples/salient_views.py [SIZE] [OUTDIR]

SIZE (default 64) voxels per axis over 192 mm; figures go to OUTDIR (default examples/figures).
Prints the table of examples/README.md.  About 12 minutes on a shared two-core CPU at the defaults.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

import cbct
import cbct.metrics as metrics
import phantoms
from planning import plan_poses, salient_views, sphere_directions, view_poses
from planning.costs import BOTH_LIMITS
from planning.gtsp import branch_cost_tensor, choose_branches
from robots import solve_poses

SID, ISO_DET = 647.7, 520.7  # the dissertation's reference distances (chapter 5 Methods), mm
FOV_RADIUS_MM = 95.0
N_VIEWS = 30


# ------------------------------------------------------------------ the cube-like phantom (exact)


def _rot_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: boxes (centre mm, half sizes mm, rotation, density added): a cube, a cavity and a dense insert
CUBE_BOXES = [
    (np.zeros(3), np.array([45.0, 45.0, 45.0]), _rot_z(25.0), 1.0),
    (np.array([-12.0, 10.0, 8.0]), np.array([14.0, 22.0, 18.0]), _rot_z(25.0), -0.6),
    (np.array([22.0, -18.0, 0.0]), np.array([7.0, 7.0, 7.0]), _rot_z(25.0), 1.0),
]


def boxes_voxelize(boxes, grid, supersample=4):
    """Mean density over each voxel (midpoint rule, ``supersample^3`` points per voxel)."""
    xs, ys, zs = grid.axes_mm()
    h = np.asarray(grid.voxel_size_mm)
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    out = np.zeros(grid.shape, dtype=np.float64)
    for oz in offs:
        for oy in offs:
            for ox in offs:
                Z, Y, X = np.meshgrid(zs + oz * h[2], ys + oy * h[1], xs + ox * h[0], indexing="ij")
                p = np.stack([X, Y, Z], axis=-1)
                for c, half, R, rho in boxes:
                    local = (p - c) @ R  # R^T (p - c)
                    out += rho * np.all(np.abs(local) <= half, axis=-1)
    return (out / supersample**3).astype(np.float32)


def boxes_line_integrals(boxes, geometry):
    """Exact line integrals (chord length x density, slab method), ``(n_views, nv, nu)`` float32."""
    nv, nu = geometry.shape
    i = np.arange(nu) - (nu - 1) / 2
    j = np.arange(nv) - (nv - 1) / 2
    out = np.zeros((geometry.n_views, nv, nu))
    for k in range(geometry.n_views):  # one view at a time: (nv, nu) rays, vectorised
        pix = (geometry.detector[k] + i[None, :, None] * geometry.u[k] + j[:, None, None] * geometry.v[k])
        s = geometry.source[k]
        d = pix - s
        length = np.linalg.norm(d, axis=-1)
        for c, half, R, rho in boxes:
            so, do = (s - c) @ R, d @ R  # box frame
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-half - so) / do
                t2 = (half - so) / do
            lo = np.where(do == 0, np.where(np.abs(so) <= half, -np.inf, np.inf), np.minimum(t1, t2))
            hi = np.where(do == 0, np.where(np.abs(so) <= half, np.inf, -np.inf), np.maximum(t1, t2))
            t_in, t_out = lo.max(axis=-1), hi.min(axis=-1)
            out[k] += rho * np.clip(t_out - t_in, 0.0, None) * length
    return out.astype(np.float32)


# ------------------------------------------------------------------ views


def circle_directions(beta_deg):
    b = np.radians(np.asarray(beta_deg, dtype=float))
    return np.stack([np.cos(b), np.sin(b), np.zeros_like(b)], axis=1)


def geometry_of(directions, shape, pitch):
    src, det = view_poses(directions, SID, ISO_DET)
    S = np.tile(np.eye(4), (len(src), 1, 1))
    S[:, :3, 3] = src
    return cbct.Geometry.from_poses(S, det, shape, pitch)


def arc_order_time(directions):
    """The reachable views of a circle (about z) in angle order along the reachable arc, starting
    after the largest gap, with the best IK branches for that order: ``(time s, view indices)``."""
    sols = solve_poses(*view_poses(directions, SID, ISO_DET))
    keep = np.flatnonzero(sols.reachable)
    beta = np.degrees(np.arctan2(directions[keep, 1], directions[keep, 0])) % 360.0
    keep, beta = keep[np.argsort(beta)], np.sort(beta)
    gaps = np.diff(np.append(beta, beta[0] + 360.0))
    start = (int(np.argmax(gaps)) + 1) % keep.size
    keep = np.roll(keep, -start)
    configs = []
    for i in keep:
        qu, qp = np.asarray(sols.utr[i]), np.asarray(sols.pa10[i])
        configs.append(np.concatenate([np.repeat(qu, len(qp), axis=0), np.tile(qp, (len(qu), 1))], axis=1))
    d = branch_cost_tensor(configs, BOTH_LIMITS)
    return choose_branches(d, np.arange(len(keep)), closed=False)[1], keep


# ------------------------------------------------------------------ main


def main(size: int = 64, outdir: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")  # a script, not the library: no display needed
    import matplotlib.pyplot as plt

    outdir = outdir or os.path.join(os.path.dirname(os.path.abspath(__file__)), "figures")
    os.makedirs(outdir, exist_ok=True)
    voxel = 192.0 / size
    grid = cbct.VolumeGrid(size, voxel)
    prior_grid = cbct.VolumeGrid(size // 2, 2 * voxel)
    n_pix = int(round(80 * size / 64))
    shape, pitch = (n_pix, n_pix), 480.0 / n_pix  # 480 mm at the detector: a 266 mm field at the isocentre
    xs, ys, zs = grid.axes_mm()
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    mask = X**2 + Y**2 + Z**2 <= FOV_RADIUS_MM**2

    sl = phantoms.shepp_logan_3d(fov_mm=180.0)
    subjects = {
        "Shepp-Logan": (sl.voxelize(grid), sl.voxelize(prior_grid), sl.line_integrals),
        "cube": (boxes_voxelize(CUBE_BOXES, grid), boxes_voxelize(CUBE_BOXES, prior_grid),
                 lambda g: boxes_line_integrals(CUBE_BOXES, g)),
    }

    t = time.perf_counter()
    cand = sphere_directions(1000)
    reach = solve_poses(*view_poses(cand, SID, ISO_DET)).reachable
    reachable = cand[reach]
    print(f"candidate directions: {reach.sum()} of {cand.shape[0]} reachable by both robots "
          f"({time.perf_counter() - t:.1f} s)")
    arc = circle_directions(np.linspace(-190.0, 10.0, N_VIEWS))
    circle = circle_directions(np.arange(360.0))
    t_circle, circle_reach = arc_order_time(circle)
    first, last = (np.degrees(np.arctan2(circle[circle_reach[[0, -1]], 1], circle[circle_reach[[0, -1]], 0])))
    print(f"full circle: the robots reach {circle_reach.size} of 360 views (beta {first:.0f} to {last:.0f} deg "
          f"the short way round); those in angle order take {t_circle:.1f} s")

    rows, volumes, chosen_sets = [], {}, {}
    for name, (truth, prior, project) in subjects.items():
        sets = {}
        for method in ("hough", "tuy"):
            t = time.perf_counter()
            sv = salient_views(prior, prior_grid, N_VIEWS, method=method, candidates=reachable, source_distance_mm=SID)
            sets[f"{N_VIEWS} {'salient' if method == 'hough' else 'Tuy'}"] = (sv.directions, time.perf_counter() - t)
        sets[f"{N_VIEWS} on the arc"] = (arc, 0.0)
        sets["360 circle"] = (circle, 0.0)
        chosen_sets[name] = sets
        for label, (dirs, select_s) in sets.items():
            if label == "360 circle":
                timing = (t_circle, np.nan, f"{circle_reach.size}/360 reachable; arc order")
            else:
                plan = plan_poses(*view_poses(dirs, SID, ISO_DET), open_path=True, time_limit=20.0)
                timing = (plan.total_time_s, plan.lower_bound_s,
                          ("optimal" if plan.optimal else "not proven") + f"; random order {plan.random_order_s:.1f} s")
            g = geometry_of(dirs, shape, pitch)
            b = project(g)
            recons = {}
            if label == "360 circle":
                t = time.perf_counter()
                recons["FDK"] = (cbct.fdk(b, g, grid), time.perf_counter() - t)
            else:
                t = time.perf_counter()
                recons["SIRT 100"] = (cbct.sirt(b, g, grid, iterations=100, lower=0.0)[0], time.perf_counter() - t)
                t = time.perf_counter()
                recons["FISTA-TV 30"] = (cbct.fista_tv(b, g, grid, tv_weight=30.0, iterations=30, lower=0.0)[0],
                                         time.perf_counter() - t)
            for algo, (vol, secs) in recons.items():
                volumes[(name, label, algo)] = vol
                rows.append((name, label, algo, *timing,
                             metrics.correlation(vol, truth, mask=mask[size // 2]),
                             metrics.rms_error(vol, truth, mask=mask),
                             metrics.relative_error_percent(vol, truth, mask=mask), secs))
                print(f"{name:<12} {label:<14} {algo:<12} time {timing[0]:6.1f} s  r {rows[-1][6]:.4f}  "
                      f"RMS {rows[-1][7]:.4f}  e {rows[-1][8]:6.2f} %  ({secs:.1f} s)", flush=True)

    print("\n| phantom | views | reconstruction | imaging time (s) | lower bound (s) | plan | r | RMS | e (%) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, label, algo, t_img, lb, note, r, rms, e, _ in rows:
        lb_text = "–" if not np.isfinite(lb) else f"{lb:.1f}"
        print(f"| {name} | {label} | {algo} | {t_img:.1f} | {lb_text} | {note} | {r:.4f} | {rms:.4f} | {e:.1f} |")

    # -- figure 1: the view directions (azimuth about z, elevation from the xy plane)
    def az_el(d):
        return np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.0), sharey=True, constrained_layout=True)
    for ax, (name, sets) in zip(axes, chosen_sets.items()):
        a, e = az_el(cand)
        ax.scatter(a[~reach], e[~reach], s=4, c="0.85", label="unreachable candidates")
        ax.scatter(a[reach], e[reach], s=4, c="0.55", label="reachable candidates")
        a, e = az_el(circle)
        ax.plot(a[circle_reach], e[circle_reach], "k.", ms=2, label=f"360 circle ({circle_reach.size} reachable)")
        for label, colour, marker in ((f"{N_VIEWS} salient", "tab:red", "o"), (f"{N_VIEWS} Tuy", "tab:blue", "s"),
                                      (f"{N_VIEWS} on the arc", "tab:green", "^")):
            a, e = az_el(sets[label][0])
            ax.scatter(a, e, s=28, facecolors="none", edgecolors=colour, marker=marker, label=label)
        ax.set_title(f"{name}: view directions (isocentre -> source)")
        ax.set_xlabel("azimuth about the patient axis z, beta (deg); -90 = source below")
        ax.set_xlim(-180, 180)
        ax.set_xticks(np.arange(-180, 181, 45))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("elevation towards +z (head) (deg)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=6, fontsize=8, markerscale=1.5)
    fig.savefig(os.path.join(outdir, "salient_views_directions.png"), dpi=110)
    plt.close(fig)

    # -- figure 2: centre slices (axial z = 0 and sagittal x = 0) per phantom and view set
    cols = [("truth", None), (f"{N_VIEWS} salient", "SIRT 100"), (f"{N_VIEWS} Tuy", "SIRT 100"),
            (f"{N_VIEWS} on the arc", "SIRT 100"), (f"{N_VIEWS} salient", "FISTA-TV 30"),
            (f"{N_VIEWS} on the arc", "FISTA-TV 30"), ("360 circle", "FDK")]
    fig, axes = plt.subplots(4, len(cols), figsize=(2.3 * len(cols) + 1.2, 9.6), constrained_layout=True)
    extent = [xs[0] - voxel / 2, xs[-1] + voxel / 2, ys[0] - voxel / 2, ys[-1] + voxel / 2]
    for p, (name, (truth, _, _)) in enumerate(subjects.items()):
        vmax = 1.05 * float(truth.max())
        for c, (label, algo) in enumerate(cols):
            vol = truth if algo is None else volumes[(name, label, algo)]
            for r_, (img, ylab) in enumerate(((vol[size // 2], "y (mm)"), (vol[:, :, size // 2], "z (mm)"))):
                ax = axes[2 * p + r_, c]
                im = ax.imshow(img, origin="lower", cmap="gray", vmin=0.0, vmax=vmax, extent=extent)
                if r_ == 0:
                    ax.set_title(f"{name}\n{label}" if algo is None else f"{label}\n{algo}", fontsize=8)
                ax.set_xlabel("x (mm)" if r_ == 0 else "y (mm)", fontsize=7)
                ax.set_ylabel(ylab if c == 0 else "", fontsize=7)
                ax.tick_params(labelsize=6)
        fig.colorbar(im, ax=axes[2 * p:2 * p + 2, :], shrink=0.8, label="attenuation (phantom units)")
    fig.suptitle("axial (z = 0) and sagittal (x = 0) centre slices", fontsize=10)
    fig.savefig(os.path.join(outdir, "salient_views_slices.png"), dpi=100)
    plt.close(fig)
    print(f"\nfigures: {outdir}/salient_views_directions.png, salient_views_slices.png")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 64, sys.argv[2] if len(sys.argv) > 2 else None)
