"""Table 5-1's cases at the dissertation's full scale, on a CPU in about a minute.

``python examples/fullsize_slab_study.py [FILTER] [SEEDS]``

The full-size scan (512 x 512 voxels of 0.5 mm in-plane, 360 views on a circle, the 1014-wide
detector of 0.388 x 0.776 mm, SID 647.7 mm, isocentre to detector 520.7 mm) of the full-size
Shepp-Logan phantom (256 mm field of view), reconstructed by FDK on a thin slab of 8 planes
around the centre slice only, from exact line integrals with the actual (perturbed) poses and
the nominal poses in the reconstruction.  The errors are the study's default model
(``cbct.study.actual_geometry`` of ``default_cases()``): each view's orientation error turns the
focal spot and the detector about the points the robots turn them about (the UTR's rotary-stage
axis, 213.6 mm from the focal spot, and the PA-10's wrist centre, 170 mm behind the detector
centre: ``robots.errors.end_effector_levers``).  Prints the correlation r on the centre slice (eq. 5.2,
inside the field of view) against the error-free reconstruction for cases 2-6.  The detector
keeps only the 64 rows the slab needs: FDK filters along rows, so the slab's values are those of
the whole volume.  ``cbct study --full`` computes the same numbers for the whole 512^3 volume
(and everything else) on a GPU.
"""
import sys, time
import numpy as np
import cbct
from cbct import metrics as m
from phantoms import shepp_logan_3d
from cbct.study import actual_geometry, default_cases

filt = sys.argv[1] if len(sys.argv) > 1 else "ram-lak"
seeds = int(sys.argv[2]) if len(sys.argv) > 2 else 1
sid, idd = 647.7, 520.7
angles = np.linspace(0, 2 * np.pi, 360, endpoint=False)
nominal = cbct.circular_geometry(angles, sid, sid + idd, (0.388, 0.776), (64, 1014))
slab = cbct.VolumeGrid((8, 512, 512), 0.5)
ph = shepp_logan_3d(fov_mm=256.0)
mask = m.fov_mask(slab, nominal, margin_px=1.0)[4]
t0 = time.time()
gold = cbct.fdk(ph.line_integrals(nominal, device="cpu"), nominal, slab, filter=filt, device="cpu")
truth = ph.voxelize(slab, supersample=2, device="cpu")
print(f"gold done {time.time()-t0:.1f}s; r(gold, phantom) = {m.correlation(gold, truth, mask=mask):.5f}", flush=True)
for case in default_cases()[1:]:  # cases 2-6, with the study's default pivots (the robots')
    rs = []
    for seed in range(seeds):
        actual, _ = actual_geometry(case, nominal, seed)
        rec = cbct.fdk(ph.line_integrals(actual, device="cpu"), nominal, slab, filter=filt, device="cpu")
        rs.append(m.correlation(rec[4], gold[4], mask=mask))
    print(f"case {case.number} ({case.position_mm} mm, {np.degrees(case.orientation_rad):.2f} deg): r vs gold = "
          f"{np.mean(rs):.5f} +- {np.std(rs):.5f}  ({time.time()-t0:.0f}s)", flush=True)
