"""The study's report (``report.md``): Table 5-2 beside the dissertation's, the figures, a
sentence per case, and the comparison with the dissertation."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["report_markdown", "ordering_verdict", "TABLE_5_2"]


# Table 5-2 of the dissertation (head CT phantom, 512^3, one realisation): RMSe (eq. 5.3), e %, r.
TABLE_5_2 = {1: (0.0, 0.0, 1.0), 2: (3.6997, 0.392, 0.999485), 3: (6.48125, 0.798, 0.998217),
             4: (4.82475, 0.551, 0.999077), 5: (6.95376, 0.985, 0.998001), 6: (18.7668, 5.412, 0.980662)}


def ordering_verdict(a: dict, b: dict, strict: bool = True) -> str:
    """Whether the mean of ``a`` is below (``strict``) or at most (not ``strict``) the mean of
    ``b``, for summaries ``{"mean", "std", "n"}`` over seeds: ``"holds"``, ``"does not hold"``,
    or, when both have several seeds and the means differ by no more than two standard errors
    of their difference, ``"is within the seeds' spread (2 s.e. = ...)"``: the seeds cannot
    tell the order apart."""
    diff = b["mean"] - a["mean"]
    if a.get("n", 1) > 1 and b.get("n", 1) > 1:
        se = float(np.sqrt(a["std"] ** 2 / a["n"] + b["std"] ** 2 / b["n"]))
        if abs(diff) <= 2 * se and se > 0:
            return f"is within the seeds' spread (2 s.e. = {2 * se:.3g})"
    return "holds" if (diff > 0 if strict else diff >= 0) else "does not hold"


def report_markdown(results: dict, figures: dict) -> str:
    """The study report: a Table 5-2-style table, the figures, a sentence per case, and how
    the numbers compare with the dissertation's."""
    cfg = results["configuration"]
    scan = results["scan"]
    lines = ["# Positioning-error sensitivity study", ""]
    lines.append(
        f"FDK ({cfg['filter']} filter) of a {'x'.join(map(str, scan['volume_shape'][::-1]))} "
        f"{'Shepp-Logan' if not cfg.get('phantom_volume') else 'loaded'} volume of {scan['voxel_size_mm'][0]:g} mm voxels"
        + (f" (band-limited by a Gaussian of sigma {cfg['phantom_blur_mm']:g} mm)" if cfg.get("phantom_blur_mm") else "")
        + f" from {scan['views']} views on a circle, "
        f"detector {scan['detector'][0]} x {scan['detector'][1]} of {scan['pixel_pitch_mm'][0]:g} x "
        f"{scan['pixel_pitch_mm'][1]:g} mm, SID {cfg['source_to_isocentre_mm']:g} mm, isocentre to detector "
        f"{cfg['isocentre_to_detector_mm']:g} mm. Projections: "
        + ("exact analytic line integrals" if cfg["projector"] == "analytic" else f"voxel ray-marching") +
        f" through the actual (perturbed) poses; reconstruction with the nominal poses. "
        f"{cfg['seeds']} seed(s) per case (mean +- standard deviation); device {results['device']['description']}; "
        f"{results['seconds']:.0f} s in all."
    )
    noise = results.get("noise")
    if noise:
        lines.append("")
        lines.append(_noise_paragraph(noise))
    lines += ["", "## Table 5-2: errors against the error-free reconstruction (gold standard"
              + (", noise-free; case 1 is the noise floor)" if noise else ")"), ""]
    lines.append("| case | errors | RMSe (eq. 5.3) | RMS | e (%) | r (centre slice) |")
    lines.append("|---|---|---|---|---|---|")
    for c in results["cases"]:
        g = c["vs_gold"]
        lines.append(f"| {c['case']} | {c['description']} | {_pm(g['rms_eq53'])} | {_pm(g['rms'])} | "
                     f"{_pm(g['relative_error_percent'], '.3f')} | {_pm(g['r'], '.6f')} |")
    lines += ["", "## Errors against the phantom itself", ""]
    lines.append("| case | RMS | e (%) | r (centre slice) |")
    lines.append("|---|---|---|---|")
    for c in results["cases"]:
        p = c["vs_phantom"]
        lines.append(f"| {c['case']} | {_pm(p['rms'])} | {_pm(p['relative_error_percent'], '.3f')} | {_pm(p['r'], '.6f')} |")
    freqs = results["mtf_frequencies_lp_per_mm"]
    if freqs:
        lines += ["", "## MTF (eq. 5.1, normalised by the phantom's own modulation)", ""]
        lines.append("| case | " + " | ".join(f"{f:g}" for f in freqs) + " |")
        lines.append("|---|" + "---|" * len(freqs))
        for c in results["cases"]:
            if "mtf" in c:
                lines.append(f"| {c['case']} | " + " | ".join(f"{v:.3f}" for v in c["mtf"]["mean"]) + " |")
        predicted = [c for c in results["cases"] if "mtf" in c and "predicted_from_errors" in c["mtf"]
                     and min(c["mtf"]["predicted_from_errors"]) < 1]
        if predicted:
            lines += ["", "Predicted from the position errors (and lever arms) alone (rays jittered at the isocentre by "
                      "`c_s ds + c_d dd`, uniform; see `cbct.study.predicted_jitter_mtf`):", ""]
            lines.append("| case | " + " | ".join(f"{f:g}" for f in freqs) + " |")
            lines.append("|---|" + "---|" * len(freqs))
            for c in predicted:
                lines.append(f"| {c['case']} | " + " | ".join(f"{v:.3f}" for v in c["mtf"]["predicted_from_errors"]) + " |")
        if noise:
            lines += ["", "With photon noise the measured MTF carries the noise too, and the prediction ignores it: "
                      "eq. 5.1 takes the maximum and minimum of each noisy profile, which noise pushes apart, so noise "
                      "raises the measured modulation (most where the true modulation is small) rather than lowering "
                      "it. Case 1's MTF (no positioning error, noise alone) shows by how much; only losses well beyond "
                      "that spread are the positioning error's."]
    lines += ["", "## Figures", ""]
    for key, title in (("mtf", "MTF vs spatial frequency (Fig. 5-1)"), ("profiles", "Line profiles (Fig. 5-3)"),
                       ("slices", "Centre slices, cases left to right (Fig. 5-4)"),
                       ("error_maps", "Error maps against the gold standard, cases left to right")):
        if key in figures:
            lines.append(f"![{title}]({figures[key]})")
            lines.append("")
            if key == "error_maps":
                lines.append(f"Grey is zero; black and white are -+{figures['error_span']:.3g}.")
                lines.append("")
    lines += ["## Case by case", ""]
    for c in results["cases"]:
        lines.append("- " + _sentence(c, results))
    lines += ["", "## Comparison with the dissertation (Table 5-2)", ""]
    lines += _comparison(results)
    return "\n".join(lines) + "\n"


def _pm(stats: dict, fmt: str = ".4g") -> str:
    if stats["n"] > 1:
        return f"{stats['mean']:{fmt}} +- {stats['std']:.2g}"
    return f"{stats['mean']:{fmt}}"


def _noise_paragraph(noise: dict) -> str:
    sigma = noise["electronic_sigma"]
    return (f"Photon noise: every case's projections, case 1 included, carry transmission noise before FDK -- Poisson "
            f"counts of i0 = {noise['i0']:g} photons per pixel without attenuation"
            + (f" plus Gaussian electronic noise of sigma {sigma:g} counts" if sigma else "")
            + f", then -log (counts below {noise['min_counts']:g} raised to it), with the phantom's density 1 "
            f"attenuating {noise['density_per_mm']:g}/mm. At each seed every case carries the same noise (drawn on the "
            "error-free projections, `cbct.study.study_noise`), so differences between cases are positioning error, "
            "not noise sampling. The gold standard stays the noise-free, error-free reconstruction: case 1 is the noise "
            "floor, and a positioning error is visible above quantum noise where its case clearly exceeds it.")


def _is_error_free(c: dict) -> bool:
    return c["kind"] == "uniform" and c["position_mm"] == 0 and c["orientation_deg"] == 0


def _sentence(c: dict, results: dict) -> str:
    g = c["vs_gold"]
    noise = results.get("noise")
    phantom = (f"against the phantom it has r = {c['vs_phantom']['r']['mean']:.6f} and "
               f"e = {c['vs_phantom']['relative_error_percent']['mean']:.2f}%")
    if _is_error_free(c) and noise:
        text = (f"Case {c['case']} ({c['name']}) has no positioning error, only photon noise: it is the noise floor, "
                f"r = {g['r']['mean']:.6f}, RMS {g['rms']['mean']:.4g} and e = {g['relative_error_percent']['mean']:.3f}% "
                f"against the noise-free gold standard")
        if "mtf" in c and results.get("gold_mtf"):
            shift = np.asarray(c["mtf"]["mean"]) - np.asarray(results["gold_mtf"])
            text += f"; noise moves its MTF by {shift.min():+.3f} to {shift.max():+.3f} from the noise-free one"
        return text + f"; {phantom}, the error of noise, FDK and discretisation."
    if _is_error_free(c):
        return (f"Case {c['case']} ({c['name']}) is the gold standard itself (r = 1, RMSe 0); {phantom}, "
                "the error of FDK and discretisation alone.")
    text = (f"Case {c['case']} ({c['description']}): r = {g['r']['mean']:.6f}, "
            f"e = {g['relative_error_percent']['mean']:.3f}% of the gold standard")
    if noise:
        floor = next((f for f in results["cases"] if _is_error_free(f)), None)
        if floor is None or not floor["vs_gold"]["rms"]["mean"] > 0:
            text += " (with noise; run the error-free case 1 too for the noise floor)"
        else:
            rms, rms0 = g["rms"]["mean"], floor["vs_gold"]["rms"]["mean"]
            alone = math.sqrt(max(rms**2 - rms0**2, 0.0))
            text += (f"; its RMS {rms:.4g} is {rms / rms0:.3g}x the noise floor's {rms0:.4g} (case {floor['case']}): "
                     f"adding in quadrature, the positioning error alone is about {alone:.3g}, "
                     f"{alone / rms0:.2g}x the noise")
    if "mtf" in c and results.get("gold_mtf"):
        drop = np.asarray(results["gold_mtf"]) - np.asarray(c["mtf"]["mean"])
        text += f"; the MTF is at most {drop.max():.3f} below the error-free one"
        if noise:
            text += " (noise included)"
    residual = c.get("correction_residuals")
    if residual:
        how = {"markers": "the marker calibration", "refine": "the refinement"}.get(c.get("correction"), "the correction")
        text += (f"; after {how} the poses are off by {residual['residual_source_mm_mean']['mean']:.3g} mm (source), "
                 f"{residual['residual_detector_mm_mean']['mean']:.3g} mm (detector centre) and "
                 f"{residual['residual_orientation_deg_mean']['mean']:.3g} deg on average "
                 f"({residual['correction_seconds']['mean']:.3g} s); with the actual poses known exactly FDK would "
                 f"reach e = {residual['known_poses_relative_error_percent']['mean']:.3f}% (a perturbed trajectory's "
                 "sampling differs from the gold standard's circle)")
    return text + "."


def _comparison(results: dict) -> list[str]:
    by_case = {c["case"]: c for c in results["cases"]}
    lines = ["Ours are on the Shepp-Logan phantom at the scale given above, theirs on a 512^3 cranial CT scan "
             "with one realisation per case, so compare orderings and magnitudes, not digits."
             + (" Theirs are noise-free; ours include the photon noise (case 1's noise floor)." if results.get("noise") else ""),
             ""]
    lines.append("| case | ours: e (%) | theirs: e (%) | ours: 1 - r | theirs: 1 - r |")
    lines.append("|---|---|---|---|---|")
    for n in sorted(by_case):
        if n in TABLE_5_2:
            g = by_case[n]["vs_gold"]
            _, e_theirs, r_theirs = TABLE_5_2[n]
            lines.append(f"| {n} | {g['relative_error_percent']['mean']:.3f} | {e_theirs:.3f} | "
                         f"{1 - g['r']['mean']:.2e} | {1 - r_theirs:.2e} |")
    checks = []
    stats = {n: by_case[n]["vs_gold"]["relative_error_percent"] for n in by_case}
    e = {n: stats[n]["mean"] for n in by_case}

    def verdict(a, b, claim, strict=True):
        if a in e and b in e:
            outcome = ordering_verdict(stats[a], stats[b], strict)
            checks.append(f"- {claim}: case {a} {e[a]:.3f}% vs case {b} {e[b]:.3f}% -> {outcome} here "
                          "(it holds in Table 5-2).")

    verdict(2, 3, "More position error is worse (2 < 3)")
    verdict(4, 5, "More position error is worse (4 < 5)")
    verdict(2, 4, "Adding orientation error does not help (2 <= 4)", strict=False)
    verdict(3, 5, "Adding orientation error does not help (3 <= 5)", strict=False)
    verdict(4, 3, "Going from 500 to 1000 um costs more than adding 0.1 deg (4 < 3)")
    if 6 in e:
        worst = max((n for n in e if by_case[n].get("correction", "none") == "none"), key=e.get)
        checks.append(f"- The uncalibrated case 6 is {'the worst' if worst == 6 else 'not the worst'} "
                      f"({e[6]:.3f}%; in Table 5-2 it is the worst at 5.41%).")
    calibrated = [n for n in (2, 3, 4, 5) if n in by_case]
    if calibrated:
        rmin = min(by_case[n]["vs_gold"]["r"]["mean"] for n in calibrated)
        checks.append(f"- Calibrated-robot cases {', '.join(map(str, calibrated))} keep r >= {rmin:.5f} "
                      "(Table 5-2: >= 0.998).")
    if 6 in e and 2 in e and e[2] > 0:
        checks.append(f"- Case 6 over case 2 relative error: {e[6] / e[2]:.1f}x here, {5.412 / 0.392:.1f}x in Table 5-2.")
    for n, c in sorted(by_case.items()):
        if c.get("correction", "none") != "none" and 2 in e and e[2] > 0:
            checks.append(f"- Case {n} ({c['description']}) over case 2: {e[n] / e[2]:.2f}x"
                          + (f" (case 6 uncorrected: {e[6] / e[2]:.2f}x)" if 6 in e else "")
                          + "; the dissertation has no corrected case.")
    notes = ["", "Why our errors are larger than Table 5-2's: each position error moves every ray of a view where it "
             "crosses the isocentre by a random amount of the order of the bound (for +-500 um about +-0.5 mm, more "
             "than a detector pixel), which blurs and streaks sharp edges. The modified Shepp-Logan phantom has "
             "ideal step edges of contrast 0.8-1.0 (its exact line integrals are not band-limited), so the error "
             "concentrates on the skull; a clinical head CT volume, forward-projected through its voxels as in the "
             "dissertation, has softer edges and much air around the head, which both lower e and raise r. "
             "To see the effect, band-limit the phantom like a clinical CT volume: `--projector raymarch "
             "--phantom-blur 0.5` (a Gaussian of sigma 0.5 mm, FWHM 1.2 mm)."]
    freqs = results.get("mtf_frequencies_lp_per_mm") or []
    for n in (2, 3):
        c = by_case.get(n)
        if c and "mtf" in c and c["mtf"].get("predicted_from_errors") and freqs:
            k = int(np.argmin(np.abs(np.asarray(freqs) - 0.5)))
            notes.append("")
            if results.get("noise"):
                notes.append(f"Without noise the MTF loss is what the error distribution predicts with no reconstruction at "
                             f"all; here, with photon noise, for case {n} at {freqs[k]:g} lp/mm the measured MTF is "
                             f"{c['mtf']['mean'][k]:.3f} and the jitter prediction (which ignores noise) "
                             f"{c['mtf']['predicted_from_errors'][k]:.3f}; case 1 shows what noise alone does to eq. 5.1 "
                             "(the dissertation reports losses of about 0.1 through most of the band for cases 2-5, "
                             "without noise).")
                break
            notes.append(f"The MTF loss is what the error distribution predicts with no reconstruction at all: for case {n} at "
                         f"{freqs[k]:g} lp/mm the measured MTF is {c['mtf']['mean'][k]:.3f} and the jitter prediction "
                         f"{c['mtf']['predicted_from_errors'][k]:.3f} (the dissertation reports losses of about 0.1 "
                         "through most of the band for cases 2-5).")
            break
    return lines + [""] + checks + notes

