"""The study's figures (PNG): centre slices, error maps, line profiles and the MTF.

Library code: every figure is drawn on its own :class:`matplotlib.figure.Figure` with the Agg
canvas, so matplotlib's global backend is never switched (a caller's interactive session is left
alone).  Every panel names its case; images carry a colour bar with the phantom's units.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["write_figures", "error_map_span"]

# x offsets (lp/mm) that keep curves of cases whose MTFs coincide (2 and 4, 3 and 5) apart
_MTF_OFFSET = 0.006
_MARKERS = "osD^vP*Xh<>p"


def _new_figure(width_in: float, height_in: float, layout: str | None = "constrained"):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out_dir: str, name: str) -> str:
    from ..io import atomic_write

    with atomic_write(os.path.join(out_dir, name), "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    return name


def error_map_span(errors: dict, calibrated=(2, 3, 4, 5)) -> float:
    """The common +- span of the error maps: the largest 99.5th percentile of |error| over the
    calibrated cases present (all cases if none is), so the small errors of cases 2-5 stay visible;
    a case beyond it (case 6) saturates, which the caption says."""
    chosen = [e for c, e in errors.items() if c in calibrated] or list(errors.values())
    span = max((float(np.percentile(np.abs(e), 99.5)) for e in chosen), default=0.0)
    return span or max((float(np.max(np.abs(e))) for e in errors.values()), default=0.0) or 1.0


def write_figures(out_dir: str, results: dict, centre_slices: dict, gold_volume, phantom_volume, grid) -> dict:
    """Write the PNG figures; returns ``{key: file name}`` for those written, plus
    ``"error_span"`` (the error maps' common span) when they are.  Without matplotlib, none."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:  # pragma: no cover - matplotlib is in the test extra
        return {}
    written = {}
    units = results.get("phantom", {}).get("units", "phantom units")
    phantom_name = results.get("phantom", {}).get("name", "phantom")
    cases = {c["case"]: c for c in results["cases"]}
    shown = [n for n in cases if n in centre_slices]
    if not shown:
        return written
    centre = grid.nz // 2
    x_mm, y_mm = grid.axes_mm()[0], grid.axes_mm()[1]
    extent = (x_mm[0], x_mm[-1], y_mm[0], y_mm[-1])

    # centre slices, one panel per case, one grey scale
    lo = float(np.percentile(phantom_volume[centre], 1))
    hi = float(np.percentile(phantom_volume[centre], 99.5))
    fig = _new_figure(2.3 * len(shown) + 1.0, 3.2)
    axes = fig.subplots(1, len(shown), squeeze=False)[0]
    for ax, n in zip(axes, shown):
        image = ax.imshow(centre_slices[n], cmap="gray", vmin=lo, vmax=hi, origin="lower", extent=extent)
        ax.set_title(f"case {n}\n{cases[n]['description']}", fontsize=8)
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0].set_ylabel("y (mm)", fontsize=7)
    bar = fig.colorbar(image, ax=list(axes), fraction=0.02, pad=0.01)
    bar.set_label(units, fontsize=7)
    bar.ax.tick_params(labelsize=6)
    fig.suptitle(f"Centre slice z = {grid.axes_mm()[2][centre]:.1f} mm of the FDK reconstruction, {phantom_name}",
                 fontsize=9)
    written["slices"] = _save(fig, out_dir, "slices.png")

    # error maps against the gold standard, one common span
    errors = {n: np.asarray(centre_slices[n], dtype=np.float64) - gold_volume[centre] for n in shown}
    span = error_map_span(errors)
    fig = _new_figure(2.3 * len(shown) + 1.0, 3.3)
    axes = fig.subplots(1, len(shown), squeeze=False)[0]
    for ax, n in zip(axes, shown):
        image = ax.imshow(errors[n], cmap="RdBu_r", vmin=-span, vmax=span, origin="lower", extent=extent)
        beyond = float(np.mean(np.abs(errors[n]) > span)) * 100
        ax.set_title(f"case {n}\n{cases[n]['description']}" + (f"\n{beyond:.1f}% saturated" if beyond >= 0.5 else ""),
                     fontsize=8)
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0].set_ylabel("y (mm)", fontsize=7)
    bar = fig.colorbar(image, ax=list(axes), fraction=0.02, pad=0.01)
    bar.set_label(f"error vs gold standard\n({units})", fontsize=7)
    bar.ax.tick_params(labelsize=6)
    fig.suptitle(f"Error maps, centre slice: one scale for all cases (+-{span:.3g}, set by cases 2-5)", fontsize=9)
    written["error_maps"] = _save(fig, out_dir, "error_maps.png")
    written["error_span"] = span

    # line profiles, one panel per case
    from .scan import profile_row_offset

    row = grid.ny // 2 + profile_row_offset(grid, results["configuration"].get("phantom", "shepp-logan"))
    fig = _new_figure(7.0, 1.5 * len(shown) + 0.8)
    axes = fig.subplots(len(shown), 1, sharex=True, squeeze=False)[:, 0]
    for ax, n in zip(axes, shown):
        ax.plot(x_mm, phantom_volume[centre, row], color="0.6", lw=1, label="phantom")
        ax.plot(x_mm, gold_volume[centre, row], color="k", lw=0.8, ls=":", label="gold standard (case 1)")
        ax.plot(x_mm, centre_slices[n][row], color="C3", lw=1, label=f"case {n}: {cases[n]['description']}")
        ax.tick_params(labelsize=6)
        ax.legend(loc="upper right", fontsize=6)
    axes[-1].set_xlabel("x (mm)", fontsize=8)
    fig.supylabel(units, fontsize=8)
    fig.suptitle(f"Line profiles along x, centre slice, row y = {y_mm[row]:.1f} mm (cf. Fig. 5-3)", fontsize=9)
    written["profiles"] = _save(fig, out_dir, "profiles.png")

    freqs = results.get("mtf_frequencies_lp_per_mm")
    if freqs:
        freqs = np.asarray(freqs, dtype=np.float64)
        with_mtf = [c for c in results["cases"] if "mtf" in c]
        fig = _new_figure(9.0, 4.6)
        ax = fig.subplots()
        for k, c in enumerate(with_mtf):
            shift = (k - (len(with_mtf) - 1) / 2) * _MTF_OFFSET
            colour = f"C{k % 10}"
            ax.errorbar(freqs + shift, c["mtf"]["mean"], yerr=c["mtf"]["std"], color=colour,
                        marker=_MARKERS[k % len(_MARKERS)], ms=4, lw=1, capsize=2,
                        label=f"case {c['case']}: {c['description']}")
            predicted = c["mtf"].get("predicted_from_errors")
            if predicted and min(predicted) < 1 and (c["position_mm"] or c["orientation_deg"]):
                ax.plot(freqs + shift, predicted, ls="--", lw=0.9, color=colour,
                        label=f"case {c['case']} predicted (error-free x jitter)")
        ax.set_xlabel("spatial frequency (lp/mm)")
        ax.set_ylabel("MTF (eq. 5.1, / phantom's own)")
        ax.set_ylim(0, 1.1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax.set_title(f"MTF per case (cf. Fig. 5-1); points offset by {_MTF_OFFSET:g} lp/mm per case to stay apart",
                     fontsize=8)
        written["mtf"] = _save(fig, out_dir, "mtf.png")
    return written
