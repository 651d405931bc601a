"""The study's report (``report.md``): each number beside the dissertation's (Table 5-2, Fig. 5-1),
the error model in one paragraph, the ratios Table 5-2 implies, orderings decided by paired
per-seed differences (the cases share their random draws), the figures, and the differences
explained."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["report_markdown", "ordering_verdict", "paired_verdict", "ratio_table", "TABLE_5_2", "TABLE_5_2_RATIOS",
           "RATIO_TOLERANCE", "linear_ratio_predictions"]

# Table 5-2 of the dissertation (head CT phantom, 512^3, one realisation): RMSe (eq. 5.3), e %, r.
TABLE_5_2 = {1: (0.0, 0.0, 1.0), 2: (3.6997, 0.392, 0.999485), 3: (6.48125, 0.798, 0.998217),
             4: (4.82475, 0.551, 0.999077), 5: (6.95376, 0.985, 0.998001), 6: (18.7668, 5.412, 0.980662)}
#: the ratios of e that Table 5-2 implies, (numerator case, denominator case) -> ratio
TABLE_5_2_RATIOS = {(3, 2): 0.798 / 0.392, (4, 2): 0.551 / 0.392, (5, 3): 0.985 / 0.798, (6, 5): 5.412 / 0.985}
#: how close a ratio must come to Table 5-2's to count as reproduced (relative)
RATIO_TOLERANCE = 0.30


def ordering_verdict(a: dict, b: dict, strict: bool = True) -> str:
    """Unpaired check on summaries ``{"mean", "std", "n"}``: whether the mean of ``a`` is below
    (``strict``) or at most the mean of ``b``; ``"holds"``, ``"does not hold"`` or, when both have
    several seeds and the means differ by no more than two standard errors of their difference,
    ``"is within the seeds' spread (2 s.e. = ...)"``.  For cases that share their random draws
    use :func:`paired_verdict`, which is the right test there."""
    diff = b["mean"] - a["mean"]
    if a.get("n", 1) > 1 and b.get("n", 1) > 1:
        se = float(np.sqrt(a["std"] ** 2 / a["n"] + b["std"] ** 2 / b["n"]))
        if abs(diff) <= 2 * se and se > 0:
            return f"is within the seeds' spread (2 s.e. = {2 * se:.3g})"
    return "holds" if (diff > 0 if strict else diff >= 0) else "does not hold"


def paired_verdict(a, b, strict: bool = True) -> dict:
    """Whether ``a < b`` (``strict``; else ``a <= b``), decided on the per-seed differences
    ``d_s = b_s - a_s`` (common random numbers: seed ``s`` of every case shares its draws).

    With ``n >= 2`` seeds, ``se = sd(d) / sqrt(n)``: the claim ``"holds"`` when ``mean(d) > 2 se``,
    ``"does not hold"`` when ``mean(d) < -2 se`` (for ``a <= b``: also when it is below zero
    by more than 2 se), else the seeds cannot tell (``"within the spread"``); a non-strict claim
    whose differences are all exactly zero holds.  One seed decides by the sign.  Returns
    ``{"verdict", "mean", "sd", "n", "text"}``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired_verdict: expected two equal-length lists of per-seed values, got {a.shape}, {b.shape}")
    d = b - a
    n = d.size
    mean = float(d.mean())
    sd = float(d.std(ddof=1)) if n > 1 else 0.0
    if not strict and np.all(d == 0):
        verdict = "holds"
    elif n == 1 or sd == 0:
        verdict = "holds" if (mean > 0 if strict else mean >= 0) else "does not hold"
    else:
        se = sd / math.sqrt(n)
        verdict = "holds" if mean > 2 * se else "does not hold" if mean < -2 * se else "within the spread"
    spread = f" +- {sd:.2g} (sd over {n} seeds)" if n > 1 else " (one seed)"
    return {"verdict": verdict, "mean": mean, "sd": sd, "n": n,
            "text": f"difference {mean:+.3g}{spread}: {verdict}"}


def ratio_table(results: dict) -> list[dict]:
    """Table 5-2's ratios of e beside ours: per ratio the mean over seeds of the per-seed ratio,
    its sd, Table 5-2's value and whether ours is within +-``RATIO_TOLERANCE``."""
    by_case = {c["case"]: c for c in results["cases"]}
    rows = []
    for (num, den), theirs in TABLE_5_2_RATIOS.items():
        if num not in by_case or den not in by_case:
            continue
        a = np.asarray(_per_seed(by_case[num]), dtype=np.float64)
        b = np.asarray(_per_seed(by_case[den]), dtype=np.float64)
        if a.shape != b.shape or not np.all(b > 0):
            continue
        ratios = a / b
        ours = float(ratios.mean())
        rows.append({"ratio": f"e(c{num})/e(c{den})", "ours": ours,
                     "sd": float(ratios.std(ddof=1)) if ratios.size > 1 else 0.0, "n": int(ratios.size),
                     "theirs": theirs, "off_percent": 100 * (ours / theirs - 1),
                     "within": abs(ours / theirs - 1) <= RATIO_TOLERANCE})
    return rows


def _per_seed(case: dict, key: str = "relative_error_percent") -> list:
    per = case.get("per_seed_vs_gold", {}).get(key)
    return per if per is not None else [case["vs_gold"][key]["mean"]]


def report_markdown(results: dict, figures: dict) -> str:
    """The study report (module docstring)."""
    cfg = results["configuration"]
    scan = results["scan"]
    phantom = results.get("phantom") or {"name": "the phantom", "units": "phantom units"}
    shape = scan["volume_shape"]
    lines = ["# Positioning-error sensitivity study", ""]
    lines.append(
        f"FDK ({cfg['filter']} filter) of {phantom['name']}, reconstructed on {shape[2]} x {shape[1]} x {shape[0]} "
        f"voxels of {scan['voxel_size_mm'][0]:g} mm ({shape[2] * scan['voxel_size_mm'][0]:g} mm across, "
        f"{shape[0] * scan['voxel_size_mm'][2]:g} mm along the rotation axis), from {scan['views']} views on a "
        f"{'circle' if cfg.get('trajectory', 'circle') == 'circle' else 'short arc'}, detector {scan['detector'][1]} x "
        f"{scan['detector'][0]} of {scan['pixel_pitch_mm'][0]:g} x {scan['pixel_pitch_mm'][1]:g} mm, SID "
        f"{cfg['source_to_isocentre_mm']:g} mm, isocentre to detector {cfg['isocentre_to_detector_mm']:g} mm. Projections: "
        + ("exact analytic line integrals" + (" blurred on the detector by the PSF" if phantom.get("blur_mm") else "")
           if cfg["projector"] == "analytic" else "voxel ray-marching") +
        " through the actual (perturbed) poses; reconstruction with the nominal poses. "
        f"{cfg['seeds']} seed(s) per case (mean +- standard deviation over seeds); device "
        f"{results['device']['description']}; {results['seconds']:.0f} s wall-clock (kernel compilation excluded)."
    )
    lines += ["", "## Error model", "", _error_model_paragraph(results)]
    noise = results.get("noise")
    if noise:
        lines += ["", _noise_paragraph(noise)]
    lines += ["", "## Table 5-2 beside ours: errors against the error-free reconstruction (gold standard"
              + (", noise-free; case 1 is the noise floor)" if noise else ")"), ""]
    lines.append("| case | errors | RMSe eq. 5.3: ours | theirs | RMS: ours | e (%): ours | theirs | r: ours | theirs |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for c in results["cases"]:
        g = c["vs_gold"]
        rmse_t, e_t, r_t = TABLE_5_2.get(c["case"], (None, None, None)) if c["kind"] == "uniform" else (None, None, None)
        lines.append(f"| {c['case']} | {c['description']} | {_pm(g['rms_eq53'])} | {_theirs(rmse_t, '.4g')} | "
                     f"{_pm(g['rms'])} | {_pm(g['relative_error_percent'], '.3f')} | {_theirs(e_t, '.3f')} | "
                     f"{_pm(g['r'], '.6f')} | {_theirs(r_t, '.6f')} |")
    lines += ["", _magnitude_notes(results)]
    ratios = ratio_table(results)
    if ratios:
        lines += ["", "## The ratios Table 5-2 implies", ""]
        lines.append(f"Per-seed ratios of e (mean +- sd over seeds) beside Table 5-2's; reproduced means within "
                     f"+-{RATIO_TOLERANCE:.0%} of theirs.")
        lines += ["", "| ratio | ours | Table 5-2 | ours vs theirs | within +-30 % |", "|---|---|---|---|---|"]
        for row in ratios:
            spread = f" +- {row['sd']:.2f}" if row["n"] > 1 else ""
            lines.append(f"| {row['ratio']} | {row['ours']:.2f}{spread} | {row['theirs']:.2f} | "
                         f"{row['off_percent']:+.0f} % | {'yes' if row['within'] else 'no'} |")
        lines += ["", _ratio_notes(results, ratios)]
    lines += ["", "## Orderings (paired per-seed differences of e)", ""]
    lines += _orderings(results)
    lines += ["", "## Errors against the phantom itself", ""]
    lines.append("| case | RMS | e (%) | r (centre slice) |")
    lines.append("|---|---|---|---|")
    for c in results["cases"]:
        p = c["vs_phantom"]
        lines.append(f"| {c['case']} | {_pm(p['rms'])} | {_pm(p['relative_error_percent'], '.3f')} | {_pm(p['r'], '.6f')} |")
    lines += _mtf_section(results)
    lines += ["", "## Figures", ""]
    for key, title in (("slices", "Centre slices, one panel per case"),
                       ("error_maps", "Error maps against the gold standard, one panel per case"),
                       ("profiles", "Line profiles (cf. Fig. 5-3)"),
                       ("mtf", "MTF vs spatial frequency (cf. Fig. 5-1)")):
        if key in figures:
            lines.append(f"![{title}]({figures[key]})")
            lines.append("")
            if key == "error_maps":
                lines.append(f"One colour scale for every case, +-{figures['error_span']:.3g} {phantom['units']}: the "
                             "largest 99.5th percentile of |error| over cases 2-5, so their small errors show; a case "
                             "beyond it (case 6) saturates, and its panel says what fraction of its pixels do.")
                lines.append("")
            if key == "slices":
                lines.append("The slices show our phantom, not the dissertation's cranial CT (its Fig. 5-4).")
                lines.append("")
    lines += ["## Case by case", ""]
    for c in results["cases"]:
        lines.append("- " + _sentence(c, results))
    return "\n".join(lines) + "\n"


def _theirs(value, fmt) -> str:
    return "" if value is None else f"{value:{fmt}}"


def _pm(stats: dict, fmt: str = ".4g") -> str:
    if stats["n"] > 1:
        return f"{stats['mean']:{fmt}} +- {stats['std']:.2g}"
    return f"{stats['mean']:{fmt}}"


def _error_model_paragraph(results: dict) -> str:
    uniform = [c for c in results["cases"] if c["kind"] == "uniform" and c["orientation_deg"]]
    pivots = {c.get("pivots", "self") for c in uniform}
    levers = any(c.get("source_lever_mm") or c.get("detector_lever_mm") for c in uniform)
    text = ("Every view's source and detector get independent errors, uniform within each case's bounds (Table 5-1): "
            "a translation of the focal spot and of the detector centre along world x, y and z, and three small "
            "rotations about world x, y and z (R = Rz Ry Rx), drawn per view; seed s draws the same unit numbers for "
            "every case, so case 3's errors are twice case 2's and case 4 adds rotations to case 2's translations. ")
    if "robots" in pivots and not levers:
        text += ("The rotations are injected where the robots make them, at their end-effector frames: the UTR sets "
                 "the tube's orientation with its rotary stage (theta3, about the vertical) and the tilt axis "
                 "(theta5, through the focal spot), so the tube turns about the rotary stage's axis and the focal spot, "
                 "on the tilt arm 213.6 mm from that axis (Table 2-3: a3 = 200 mm, d5 = 75 mm), swings by angle x "
                 "213.6 mm; the PA-10's spherical wrist turns the detector about the wrist centre, 70 mm behind the "
                 "flange (d6), and the panel centre sits 100 mm in front of the flange (the detector mount of "
                 "robots.views), so the detector swings on a 170 mm lever and also turns in its own plane. A rotation "
                 "of 0.1 deg thus moves the focal spot by up to 0.37 mm and the detector centre by up to 0.30 mm "
                 "(each of the three angles; `robots.errors.end_effector_levers`). Table 5-1 does not say where the "
                 "rotations act; turning each end effector about itself (`pivots = \"self\"`) leaves a point source "
                 "unchanged and moves the rays by at most ~0.1 mm at the detector's edge, which is why that reading "
                 "gives orientation errors no measurable effect.")
    elif levers:
        text += "The rotations turn the focal spot and the detector about pivots on the central ray at the stated levers."
    else:
        text += ("The rotations turn the focal spot and the detector about themselves (`pivots = \"self\"`): a point "
                 "source's orientation has no effect, and the detector's turn moves rays only away from its centre.")
    return text


def _magnitude_notes(results: dict) -> str:
    by_case = {c["case"]: c for c in results["cases"]}
    phantom = results.get("phantom") or {}
    e_over_rms = [TABLE_5_2[n][1] / TABLE_5_2[n][0] for n in (2, 3, 4, 5, 6)]
    ours = [by_case[n]["vs_gold"]["relative_error_percent"]["mean"] / by_case[n]["vs_gold"]["rms_eq53"]["mean"]
            for n in (2, 3, 4, 5, 6) if n in by_case and by_case[n]["vs_gold"]["rms_eq53"]["mean"] > 0]
    text = ("Magnitudes. RMSe by eq. 5.3 as printed, (1/IJK) sqrt(sum (f - f0)^2), depends on the number of voxels "
            f"compared and on the units (theirs are the values of a 512^3 CT volume, ours {phantom.get('units', 'phantom units')} "
            "on the voxels of our grid inside the field of view), so only e and r compare across studies. "
            f"The dissertation's own e and RMSe are not mutually consistent: with e = ||f - f0|| / ||f0|| and eq. 5.3 "
            f"on one volume, e / RMSe would be the same constant IJK / ||f0|| for every case, but it runs "
            f"{min(e_over_rms):.3f} to {max(e_over_rms):.3f} across cases 2-6 (case 6 highest)"
            + (f"; ours is constant ({min(ours):.4g} to {max(ours):.4g})" if ours else "") + ". "
            "Air around the head does not lower e: zero-valued voxels add nothing to ||f0|| (nor, where the errors "
            "leave them near zero, to ||f - f0||). What sets e is edge contrast per unit volume against the mean "
            "density: ")
    if phantom.get("kind") == "shepp-logan":
        text += ("the Shepp-Logan phantom scaled to fill this small field of view has about "
                 "(head size / field of view) times more edge per unit area than a head (4x for a 256 mm head in "
                 "64 mm), and its exact line integrals are not band-limited (ideal step edges, whose error grows "
                 "like the square root of the shift, not linearly), so its e is many times Table 5-2's.")
    else:
        width_mm = results["scan"]["volume_shape"][2] * results["scan"]["voxel_size_mm"][0]
        where = ("the whole head in the field of view" if width_mm >= 150 else "the field of view a central region of it")
        text += (f"this study's head is life size (skull 138 x 184 mm) with {where}, "
                 "so the edge density per unit volume is a head's, and it is band-limited by a stated Gaussian PSF "
                 f"(sigma {phantom.get('blur_mm', 0):g} mm) where a cranial CT volume is band-limited by its scanner; "
                 "the dissertation's head CT (its edges, noise texture and the scanner's own MTF) is not available, "
                 "so equal magnitudes are not expected -- the ratios below are the reproducible part.")
    shape = results["scan"]["volume_shape"]
    if phantom.get("kind") == "head" and shape[1] * results["scan"]["voxel_size_mm"][0] < 150:
        text += (" r is computed on the centre slice (eq. 5.2), so it depends on how much the slice itself varies: "
                 "this field of view is inside the skull, where the slice varies only by soft-tissue contrast and "
                 "the fine detail, while the dissertation's whole 512 x 512 slice includes the skull and air, whose "
                 "large variance puts r nearer 1 for the same error (`--full` computes it on the whole slice).")
    return text


def linear_ratio_predictions(results: dict) -> dict:
    """Table 5-2's ratios as the error model predicts them in the linear regime (e proportional
    to the RMS ray shift, ``sqrt(V_position + V_orientation)`` of
    :func:`cbct.study.errors.ray_shift_variance`): ``{(num, den): ratio}``."""
    V = {c["case"]: c.get("ray_shift_variance") for c in results["cases"]}
    out = {}
    for num, den in TABLE_5_2_RATIOS:
        if V.get(num) and V.get(den):
            top = V[num]["position_mm2"] + V[num]["orientation_mm2"]
            bottom = V[den]["position_mm2"] + V[den]["orientation_mm2"]
            if bottom > 0:
                out[(num, den)] = math.sqrt(top / bottom)
    return out


def _ratio_notes(results: dict, ratios: list[dict]) -> str:
    linear = linear_ratio_predictions(results)
    V = {c["case"]: c.get("ray_shift_variance") for c in results["cases"]}
    text = ("Why the ratios come out as they do: for shifts small against the object's blur, e grows linearly with "
            "the rays' displacement, and independent errors add in quadrature, so e(c3)/e(c2) = 2 (position errors "
            "doubled) and e(c4)/e(c2) = sqrt(1 + V_o / V_p), V_p and V_o the variances of a ray's shift at the "
            "isocentre from the position and the orientation errors (`cbct.study.errors.ray_shift_variance`: "
            "c_s = 520.7/1168.4 of the focal spot's shift and c_d = 647.7/1168.4 of the detector's reach a ray).")
    if V.get(2) and V.get(4) and V[2]["position_mm2"] > 0:
        text += (f" With this error model V_p = {V[2]['position_mm2']:.3f} mm^2 for 500 um and V_o = "
                 f"{V[4]['orientation_mm2']:.3f} mm^2 for 0.1 deg ({V[4]['orientation_mm2'] / V[2]['position_mm2']:.2f} "
                 "V_p), so the linear regime predicts " + ", ".join(
                     f"e(c{n})/e(c{d}) = {r:.2f}" for (n, d), r in linear.items()) + ".")
    text += (" Table 5-2's own ratios are not consistent with any one linear model: 1.41 for case 4 needs V_o = 1.0 "
             "V_p, 1.23 for case 5 needs V_o = 2.0 V_p, and 5.5 for case 6 needs the orientation term to grow as fast "
             "as 1.2 deg / 0.1 deg predicts with V_o near 1 V_p, i.e. levers of about 280 mm and e still linear at "
             "shifts of 2-3 mm. Case 6 shifts rays by about 2 mm rms, beyond the phantom's blur, where e grows more "
             "slowly than linearly (the error at a blurred edge saturates at the edge's contrast), so our e(c6)/e(c5) "
             "stays below the linear prediction; cases 2-5 shift rays by 0.3-0.6 mm, where the linear regime holds "
             "roughly (e(c3)/e(c2) near 2 shows how well).")
    off = [r for r in ratios if not r["within"]]
    if off:
        text += " Off by more than 30 % here: " + "; ".join(
            f"{r['ratio']} {r['ours']:.2f} vs {r['theirs']:.2f} ({r['off_percent']:+.0f} %"
            + (f"; linear prediction {linear[tuple(int(x) for x in r['ratio'].replace('e(c', '').replace(')', '').split('/'))]:.2f}"
               if tuple(int(x) for x in r['ratio'].replace('e(c', '').replace(')', '').split('/')) in linear else "")
            + ")" for r in off) + "."
    else:
        text += " Here every ratio is within 30 % of Table 5-2's."
    return text


def _orderings(results: dict) -> list[str]:
    by_case = {c["case"]: c for c in results["cases"]}
    lines = []

    def check(a, b, claim, strict=True):
        if a in by_case and b in by_case:
            pa, pb = _per_seed(by_case[a]), _per_seed(by_case[b])
            if len(pa) != len(pb):
                return
            v = paired_verdict(pa, pb, strict)
            lines.append(f"- {claim}: e(case {b}) - e(case {a}) = {v['text']} (it holds in Table 5-2).")

    check(2, 3, "More position error is worse (2 < 3)")
    check(4, 5, "More position error is worse (4 < 5)")
    check(2, 4, "Adding orientation error does not help (2 <= 4)", strict=False)
    check(3, 5, "Adding orientation error does not help (3 <= 5)", strict=False)
    check(4, 3, "Going from 500 to 1000 um costs more than adding 0.1 deg (4 < 3)")
    for n in (2, 3, 4, 5):
        check(n, 6, f"The uncalibrated case 6 is worse than case {n}")
    for n, c in sorted(by_case.items()):
        if c.get("correction", "none") != "none" and 2 in by_case:
            e2 = by_case[2]["vs_gold"]["relative_error_percent"]["mean"]
            e6 = by_case[6]["vs_gold"]["relative_error_percent"]["mean"] if 6 in by_case else None
            if e2 > 0:
                lines.append(f"- Case {n} ({c['description']}) over case 2: "
                             f"{c['vs_gold']['relative_error_percent']['mean'] / e2:.2f}x"
                             + (f" (case 6 uncorrected: {e6 / e2:.2f}x)" if e6 is not None else "")
                             + "; the dissertation has no corrected case.")
    if not lines:
        lines.append("- (too few cases for the orderings of Table 5-2)")
    lines.append("")
    one_seed = all(len(_per_seed(c)) == 1 for c in by_case.values())
    lines.append("Each difference is per seed (the cases share their draws, so the pairing removes the draws' own "
                 "variation); a claim holds where the mean difference exceeds two standard errors of the mean."
                 + (" With one seed there is no spread to test against: each claim above is decided by the sign of "
                    "its single difference, and several seeds (--seeds) are needed to test it." if one_seed else ""))
    return lines


def _mtf_section(results: dict) -> list[str]:
    freqs = results.get("mtf_frequencies_lp_per_mm")
    if not freqs:
        return []
    lines = ["", "## MTF (eq. 5.1, normalised by the phantom's own modulation; cf. Fig. 5-1)", ""]
    lines.append("| case | " + " | ".join(f"{f:g}" for f in freqs) + " |")
    lines.append("|---|" + "---|" * len(freqs))
    for c in results["cases"]:
        if "mtf" in c:
            lines.append(f"| {c['case']} | " + " | ".join(f"{v:.3f}" for v in c["mtf"]["mean"]) + " |")
    predicted = [c for c in results["cases"] if "mtf" in c and c["mtf"].get("predicted_from_errors")
                 and not _is_error_free(c)]
    if predicted:
        lines += ["", "Predicted: the error-free MTF times the factor the error distribution gives on its own (rays "
                  "jittered at the isocentre by independent uniform terms, `cbct.study.predicted_jitter_mtf`):", ""]
        lines.append("| case | " + " | ".join(f"{f:g}" for f in freqs) + " |")
        lines.append("|---|" + "---|" * len(freqs))
        for c in predicted:
            lines.append(f"| {c['case']} | " + " | ".join(f"{v:.3f}" for v in c["mtf"]["predicted_from_errors"]) + " |")
    gold = results.get("gold_mtf")
    by_case = {c["case"]: c for c in results["cases"] if "mtf" in c}
    if gold and by_case:
        f = np.asarray(freqs)
        losses = {n: np.asarray(gold) - np.asarray(c["mtf"]["mean"]) for n, c in by_case.items() if n in (2, 3, 4, 5)}
        if losses:
            mid = (f >= 0.2) & (f <= 0.8)
            text = ("Against Fig. 5-1: the dissertation reports a loss of about 0.1 of the DC value through most of the "
                    "band for cases 2-5. Ours, averaged over 0.2-0.8 lp/mm: "
                    + ", ".join(f"case {n} {float(losses[n][mid].mean()):.2f}" for n in sorted(losses))
                    + ". The loss a uniform jitter causes grows with frequency (a product of sincs), so a flat 0.1 "
                    "through the band is not what independent per-view errors produce, and the dissertation's "
                    "sine phantom, eq. 5.1 on one row and one realisation leave its curves with a large spread "
                    "(its own last point 'subject to high error'). Where our prediction falls to about zero "
                    "(above ~0.5 lp/mm for the 1000 um cases) the measured curve stays on a floor: eq. 5.1 takes "
                    "the maximum and minimum of a row, and the streaks the errors leave give a row a modulation "
                    "even where the pattern's own is gone, so the measurement there is a noise floor, not the MTF.")
            lines += ["", text]
    if results.get("noise"):
        lines += ["", "With photon noise the measured MTF carries the noise too, and the prediction ignores it: eq. 5.1 "
                  "takes the maximum and minimum of each noisy profile, which noise pushes apart; case 1's MTF (noise "
                  "alone) shows by how much."]
    return lines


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
    if c["kind"] == "uniform" and c["case"] in TABLE_5_2:
        text += f" (Table 5-2: r = {TABLE_5_2[c['case']][2]:.6f}, e = {TABLE_5_2[c['case']][1]:.3f}%)"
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
