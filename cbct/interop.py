"""Geometry to and from other toolkits: ASTRA, RTK, projection-matrix files.

One table of conventions (ours as :mod:`cbct.geometry` states them, beside each toolkit's own;
each row checked against the toolkit or its documented formula in ``tests/test_interop.py``):

==========================  ===============================================  ============================================
toolkit                     its description                                  ours (``Geometry(s, d, u, v, (nv, nu))``)
==========================  ===============================================  ============================================
ASTRA ``cone_vec``          rows ``(src, d, u, v)``, ``DetectorRowCount``    the same numbers (:meth:`Geometry.to_cone_vec`)
                            = nv, ``DetectorColCount`` = nu
ASTRA ``cone``              angle θ: source ``SOD (sin θ, -cos θ, 0)``,      β = θ - 90°: source ``SOD (cos β, sin β, 0)``
                            detector ``ODD (-sin θ, cos θ, 0)``,
                            ``u = dsx (cos θ, sin θ, 0)``, ``v = (0,0,dsy)``
ASTRA data                  projections ``(rows, views, cols)``,             projections ``(views, rows, cols)``
                            volume ``(slices z, rows y, cols x)``            (:func:`astra_projections`), volume the same
ASTRA ``vol_geom``          ``WindowMin/MaxX/Y/Z`` = outer faces of the      ``VolumeGrid``: centre of voxel [0,0,0]
                            voxels (mm)                                      = ``WindowMin + voxel / 2``
RTK                         world = our world; rotation axis +y; per view    source = Rᵀ (sox, soy, SID); pixel (i, j) at
``ThreeDCircularProjection  SID, SDD, GantryAngle a, OutOfPlaneAngle o,      Rᵀ (o_u + i du + pox, o_v + j dv + poy, SID-SDD)
Geometry`` (XML)            InPlaneAngle p (degrees), SourceOffsetX/Y,       with R = Rz(-p) Ry(-a) Rx(-o) (ITK's Euler
                            ProjectionOffsetX/Y (mm); projection image       ZYX); u = Rᵀ (du, 0, 0), v = Rᵀ (0, dv, 0);
                            origin (o_u, o_v) and spacing (du, dv)           default origin: centred, -(n-1)/2 · spacing
RTK matrices                3x4, world -> detector *physical* (mm from the   ours map to pixel *indices* and are scaled so
                            projection image origin), w = depth - SID < 0    that w = 1 at the isocentre
projection-matrix files     3x4 per view in pixel indices (column i, row j)  :meth:`Geometry.from_matrices` /
                            (3 lines of 4, or 12 numbers on one line)        :meth:`Geometry.to_matrices`
TIGRE ``geo`` (Python       world = our world (image centre at offOrigin);   s = E (DSO, 0, 0) + c, d = E (DSO - DSD, offU,
order: nDetector (nV, nU),  angle (α, θ, ψ): E = Rz(α) Ry(θ) Rz(ψ); source    offV) + c, u = E D (0, dU, 0), v = E D (0, 0,
dDetector (dV, dU),         (DSO, 0, 0), detector centre (DSO - DSD, offU,   -dV) with D = Rz(roll) Ry(pitch) Rx(yaw) and
offDetector (V, U),         offV), u along +y, row index along -z; detector  c = COR (-sin α, cos α, 0); a circle is our
rotDetector (yaw, pitch,    tilt rotDetector; COR shift; projections         circle at β = α with v pointing down (-z);
roll))                      ``(angles, nV, nU)``                             the data arrays are the same
==========================  ===============================================  ============================================

At gantry angle a (no offsets or tilts) RTK puts the source at ``SID (sin a, 0, cos a)`` with
``û = (cos a, 0, -sin a)``, ``v̂ = (0, 1, 0)``: an RTK circular scan turns about our *y* axis.  The
world frames are not relabelled (a volume's physical coordinates are the same in RTK, ITK and
here); use :meth:`Geometry.transformed` to move a scan about another axis.

RTK's detector is a rectangle facing the source (``u ⟂ v``, ``u x v`` towards the source) with one
pixel spacing for the whole stack: geometries that are not (skewed pixels, a mirrored detector,
pitch varying by view) are refused by :func:`to_rtk`.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET

import numpy as np

from .atomic import atomic_write
from .geometry import Geometry, VolumeGrid, _check_geometry

__all__ = ["from_astra", "to_astra", "astra_vol_geom", "grid_from_astra", "astra_projections", "from_astra_projections",
           "RTKParameters", "from_rtk", "to_rtk", "rtk_matrices", "read_rtk_geometry", "write_rtk_geometry",
           "read_projection_matrices", "write_projection_matrices", "from_tigre", "to_tigre"]


# -- ASTRA ------------------------------------------------------------------------------------------

def to_astra(geometry: Geometry) -> dict:
    """ASTRA ``cone_vec`` ``proj_geom`` dict (``astra.create_proj_geom('cone_vec', nv, nu, vectors)``)."""
    g = _check_geometry(geometry)
    return {"type": "cone_vec", "DetectorRowCount": g.nv, "DetectorColCount": g.nu, "Vectors": g.to_cone_vec()}


def from_astra(proj_geom: dict) -> Geometry:
    """Geometry from an ASTRA ``cone`` or ``cone_vec`` ``proj_geom`` dict."""
    if not isinstance(proj_geom, dict) or "type" not in proj_geom:
        raise ValueError("proj_geom: expected an ASTRA projection geometry dict with a 'type'")
    kind = proj_geom["type"]
    try:
        shape = (int(proj_geom["DetectorRowCount"]), int(proj_geom["DetectorColCount"]))
        if kind == "cone_vec":
            return Geometry.from_cone_vec(np.asarray(proj_geom["Vectors"], dtype=np.float64), shape)
        if kind == "cone":
            theta = np.atleast_1d(np.asarray(proj_geom["ProjectionAngles"], dtype=np.float64))
            sod = float(proj_geom["DistanceOriginSource"])
            odd = float(proj_geom["DistanceOriginDetector"])
            dsx, dsy = float(proj_geom["DetectorSpacingX"]), float(proj_geom["DetectorSpacingY"])
    except KeyError as exc:
        raise ValueError(f"proj_geom: ASTRA {kind!r} geometry without {exc.args[0]!r}") from None
    if kind != "cone":
        raise ValueError(f"proj_geom: type {kind!r}, expected 'cone' or 'cone_vec' (cone-beam)")
    s, c = np.sin(theta), np.cos(theta)
    zero = np.zeros_like(theta)
    # astra.geom_2vec's formulas for 'cone'
    return Geometry(np.stack([s * sod, -c * sod, zero], 1), np.stack([-s * odd, c * odd, zero], 1),
                    np.stack([c * dsx, s * dsx, zero], 1), np.stack([zero, zero, zero + dsy], 1), shape)


def astra_vol_geom(grid: VolumeGrid) -> dict:
    """ASTRA ``vol_geom`` dict of a grid (``astra.create_vol_geom(nx, ny, nz, minx, maxx, miny, maxy, minz, maxz)``)."""
    lo, hi = grid.bounds_mm
    return {"GridColCount": grid.nx, "GridRowCount": grid.ny, "GridSliceCount": grid.nz,
            "option": {"WindowMinX": float(lo[0]), "WindowMaxX": float(hi[0]), "WindowMinY": float(lo[1]),
                       "WindowMaxY": float(hi[1]), "WindowMinZ": float(lo[2]), "WindowMaxZ": float(hi[2])}}


def grid_from_astra(vol_geom: dict) -> VolumeGrid:
    """VolumeGrid of an ASTRA ``vol_geom`` dict (without window options: ASTRA's default, 1 mm
    voxels centred on the origin)."""
    try:
        n = np.array([int(vol_geom["GridColCount"]), int(vol_geom["GridRowCount"]), int(vol_geom["GridSliceCount"])])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"vol_geom: expected GridColCount, GridRowCount, GridSliceCount ({exc})") from None
    opt = vol_geom.get("option", {}) or {}
    lo = np.array([float(opt.get(f"WindowMin{a}", -n[k] / 2)) for k, a in enumerate("XYZ")])
    hi = np.array([float(opt.get(f"WindowMax{a}", n[k] / 2)) for k, a in enumerate("XYZ")])
    voxel = (hi - lo) / n
    if np.any(~(voxel > 0)):
        raise ValueError(f"vol_geom: window {lo.tolist()} .. {hi.tolist()} is empty or reversed")
    return VolumeGrid(tuple(n[::-1]), tuple(voxel), tuple(lo + voxel / 2))


def astra_projections(projections) -> np.ndarray:
    """Our ``(views, rows, cols)`` as ASTRA's ``(rows, views, cols)`` (a contiguous copy)."""
    return np.ascontiguousarray(np.asarray(projections).transpose(1, 0, 2))


def from_astra_projections(sinogram) -> np.ndarray:
    """ASTRA's ``(rows, views, cols)`` as our ``(views, rows, cols)`` (a contiguous copy)."""
    return np.ascontiguousarray(np.asarray(sinogram).transpose(1, 0, 2))


# -- RTK ---------------------------------------------------------------------------------------------

_RTK_KEYS = ("SourceToIsocenterDistance", "SourceToDetectorDistance", "GantryAngle", "ProjectionOffsetX",
             "ProjectionOffsetY", "OutOfPlaneAngle", "InPlaneAngle", "SourceOffsetX", "SourceOffsetY")
_RTK_FIELDS = ("sid", "sdd", "gantry_deg", "projection_offset_x", "projection_offset_y", "out_of_plane_deg",
               "in_plane_deg", "source_offset_x", "source_offset_y")


class RTKParameters(dict):
    """Per-view RTK parameters (arrays in mm and degrees) with the projection image's
    ``spacing`` ``(du, dv)`` and ``origin`` ``(o_u, o_v)`` (mm); keys :data:`_RTK_FIELDS`."""


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rtk_rotation(gantry_deg, out_of_plane_deg, in_plane_deg) -> np.ndarray:
    """RTK's rotation (world -> rotated frame): ComputeRotationHomogeneousMatrix(-o, -a, -p),
    an ITK Euler3DTransform in its default ZXY order, i.e. Rz(-p) Rx(-o) Ry(-a) (checked against
    RTK's GetRotationMatrix in tests/test_interop.py)."""
    a, o, p = (np.deg2rad(np.asarray(x, dtype=np.float64)) for x in (gantry_deg, out_of_plane_deg, in_plane_deg))
    return _rot_z(-p) @ _rot_x(-o) @ _rot_y(-a)


def _centred_origin(shape, spacing):
    nv, nu = shape
    return (-(nu - 1) / 2.0 * spacing[0], -(nv - 1) / 2.0 * spacing[1])


def _pair(name, value) -> tuple[float, float]:
    a = np.broadcast_to(np.asarray(value, dtype=np.float64), (2,))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected two finite numbers (u, v) in mm, got {value!r}")
    return float(a[0]), float(a[1])


def from_rtk(parameters: dict, shape, spacing=None, origin=None) -> Geometry:
    """Geometry from RTK per-view parameters (``sid``, ``sdd``, ``gantry_deg``, ... arrays or
    scalars; see :data:`_RTK_FIELDS`), the detector ``shape`` ``(nv, nu)`` and the projection
    image's ``spacing`` ``(du, dv)`` and ``origin`` (default: ``parameters['spacing']`` /
    ``['origin']``, else a centred origin)."""
    spacing = _pair("spacing", parameters.get("spacing") if spacing is None else spacing)
    if not (spacing[0] > 0 and spacing[1] > 0):
        raise ValueError(f"spacing: expected positive pixel spacings (du, dv) in mm, got {spacing}")
    if origin is None:
        origin = parameters.get("origin")
    origin = _centred_origin(shape, spacing) if origin is None else _pair("origin", origin)
    values = np.broadcast_arrays(*(np.atleast_1d(np.asarray(parameters.get(k, 0.0), dtype=np.float64))
                                   for k in _RTK_FIELDS))
    sid, sdd, gantry, pox, poy, oop, inp, sox, soy = values
    R = _rtk_rotation(gantry, oop, inp)
    Rt = np.swapaxes(R, 1, 2)
    nv, nu = int(shape[0]), int(shape[1])
    source = np.einsum("nij,nj->ni", Rt, np.stack([sox, soy, sid], 1))
    centre = np.stack([origin[0] + (nu - 1) / 2.0 * spacing[0] + pox, origin[1] + (nv - 1) / 2.0 * spacing[1] + poy,
                       sid - sdd], 1)
    detector = np.einsum("nij,nj->ni", Rt, centre)
    return Geometry(source, detector, spacing[0] * Rt[:, :, 0], spacing[1] * Rt[:, :, 1], (nv, nu))


def to_rtk(geometry: Geometry, origin=None, tolerance: float = 1e-9) -> RTKParameters:
    """RTK parameters of a geometry (inverse of :func:`from_rtk`); ``origin`` of the projection
    image defaults to centred.  Raises ``ValueError`` for detectors RTK cannot describe."""
    g = _check_geometry(geometry)
    pitch = g.pixel_pitch_mm
    spacing = (float(np.median(pitch[:, 0])), float(np.median(pitch[:, 1])))
    k = int(np.argmax(np.abs(pitch - spacing).max(axis=1)))
    if np.abs(pitch[k] - spacing).max() > tolerance * max(spacing) * 1e3:
        raise ValueError(f"geometry: pixel pitch {pitch[k].tolist()} mm in view {k} differs from {list(spacing)}; "
                         "RTK has one spacing for the whole projection stack")
    uh = g.u / np.linalg.norm(g.u, axis=1)[:, None]
    vh = g.v / np.linalg.norm(g.v, axis=1)[:, None]
    skew = np.abs(np.einsum("ij,ij->i", uh, vh))
    if skew.max() > 1e-6:
        k = int(np.argmax(skew))
        raise ValueError(f"geometry: detector axes u and v are not perpendicular in view {k} (|cos| = {skew[k]:.3g}); "
                         "RTK's detector is rectangular")
    nh = np.cross(uh, vh)
    facing = np.einsum("ij,ij->i", g.source - g.detector, nh)
    if np.any(facing <= 0):
        k = int(np.flatnonzero(facing <= 0)[0])
        raise ValueError(f"geometry: u x v points away from the source in view {k} (a mirrored detector); RTK needs "
                         "u x v towards the source: reverse the column or row order (and u or v) first")
    R = np.stack([uh, vh, nh], axis=1)  # rows: the rotated frame's axes in world coordinates
    # R = Rz(-p) Rx(-o) Ry(-a): R[2] = (cos o sin a, -sin o, cos o cos a), R[:, 1] = (cos o sin p, cos o cos p, -sin o)
    # (|o| <= 90 deg; at |o| = 90 deg gantry and in-plane angles are one rotation: all of it goes to the gantry)
    o = -np.arcsin(np.clip(R[:, 2, 1], -1.0, 1.0))
    a = np.arctan2(R[:, 2, 0], R[:, 2, 2])
    p = np.arctan2(R[:, 0, 1], R[:, 1, 1])
    gantry = np.mod(np.rad2deg(a), 360.0)
    s_rot = np.einsum("nij,nj->ni", R, g.source)
    d_rot = np.einsum("nij,nj->ni", R, g.detector)
    origin = _centred_origin(g.shape, spacing) if origin is None else _pair("origin", origin)
    nv, nu = g.shape
    params = RTKParameters(
        sid=s_rot[:, 2], sdd=s_rot[:, 2] - d_rot[:, 2], gantry_deg=gantry,
        projection_offset_x=d_rot[:, 0] - (origin[0] + (nu - 1) / 2.0 * spacing[0]),
        projection_offset_y=d_rot[:, 1] - (origin[1] + (nv - 1) / 2.0 * spacing[1]),
        out_of_plane_deg=np.mod(np.rad2deg(o) + 180.0, 360.0) - 180.0,
        in_plane_deg=np.mod(np.rad2deg(p) + 180.0, 360.0) - 180.0,
        source_offset_x=s_rot[:, 0], source_offset_y=s_rot[:, 1])
    params["spacing"], params["origin"] = spacing, origin
    return params


def rtk_matrices(parameters: dict) -> np.ndarray:
    """RTK's 3x4 projection matrices ``(n, 3, 4)`` (world mm -> detector physical mm, the
    ``<Matrix>`` of its XML): ProjectionTranslation(sox - pox, soy - poy) . Magnification(-SDD,
    -SID) . SourceTranslation(-sox, -soy, 0) . Rotation."""
    values = np.broadcast_arrays(*(np.atleast_1d(np.asarray(parameters.get(k, 0.0), dtype=np.float64))
                                   for k in _RTK_FIELDS))
    sid, sdd, gantry, pox, poy, oop, inp, sox, soy = values
    n = sid.size
    R = np.zeros((n, 4, 4))
    R[:, :3, :3] = _rtk_rotation(gantry, oop, inp)
    R[:, 3, 3] = 1
    S = np.tile(np.eye(4), (n, 1, 1))
    S[:, 0, 3], S[:, 1, 3] = -sox, -soy
    M = np.zeros((n, 3, 4))
    M[:, 0, 0] = M[:, 1, 1] = -sdd
    M[:, 2, 2] = 1
    M[:, 2, 3] = -sid
    T = np.tile(np.eye(3), (n, 1, 1))
    T[:, 0, 2], T[:, 1, 2] = sox - pox, soy - poy
    return T @ M @ S @ R


# (phantoms.analytic checks a density the same way; each message names its own source, an XML
# element here, a dataclass field there, so the few lines stay in each)
def _float(path, element, name) -> float:
    try:
        value = float(element.text)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: <{name}> holds {element.text!r}, expected a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{path}: <{name}> holds {element.text!r}, expected a finite number")
    return value


def read_rtk_geometry(path, shape, spacing, origin=None, expected_count: int | None = None) -> Geometry:
    """Geometry from an RTK ``ThreeDCircularProjectionGeometry`` XML file (``rtksimulatedgeometry``,
    ``ThreeDCircularProjectionGeometryXMLFileWriter``).  ``shape = (nv, nu)``, ``spacing =
    (du, dv)`` and ``origin`` (default centred) describe the projection images, which the XML
    does not hold.  Each ``<Matrix>`` present is checked against the parameters.  Raises a
    one-line ``ValueError`` naming the file: not RTK XML, a cylindrical detector, a count other
    than ``expected_count``, a matrix that disagrees."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: file does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{path}: not an XML file ({exc})") from None
    if root.tag != "RTKThreeDCircularGeometry":
        raise ValueError(f"{path}: root element <{root.tag}>, expected <RTKThreeDCircularGeometry> (an RTK geometry file)")
    defaults = {}
    for name in (*_RTK_KEYS, "RadiusCylindricalDetector"):
        e = root.find(name)
        if e is not None:
            defaults[name] = _float(path, e, name)
    projections = root.findall("Projection")
    if not projections:
        raise ValueError(f"{path}: no <Projection> elements")
    if expected_count is not None and len(projections) != expected_count:
        raise ValueError(f"{path}: {len(projections)} projections, expected {expected_count} (one per image)")
    rows = {k: np.zeros(len(projections)) for k in _RTK_FIELDS}
    stored = []
    for n, proj in enumerate(projections):
        values = dict(defaults)
        for name in (*_RTK_KEYS, "RadiusCylindricalDetector"):
            e = proj.find(name)
            if e is not None:
                values[name] = _float(path, e, f"Projection {n} {name}")
        if values.get("RadiusCylindricalDetector", 0.0) != 0.0:
            raise ValueError(f"{path}: projection {n} has a cylindrical detector (RadiusCylindricalDetector "
                             f"{values['RadiusCylindricalDetector']:g}); only flat panels are supported")
        for name in ("SourceToIsocenterDistance", "SourceToDetectorDistance", "GantryAngle"):
            if name not in values:
                raise ValueError(f"{path}: projection {n} has no <{name}>")
        for key, field in zip(_RTK_KEYS, _RTK_FIELDS):
            rows[field][n] = values.get(key, 0.0)
        m = proj.find("Matrix")
        if m is not None:
            try:
                stored.append((n, np.array(m.text.split(), dtype=np.float64).reshape(3, 4)))
            except (AttributeError, ValueError):
                raise ValueError(f"{path}: projection {n} <Matrix> is not 12 numbers") from None
    if stored:
        mine = rtk_matrices(rows)
        for n, matrix in stored:
            scale = np.abs(matrix).max()
            if np.abs(mine[n] - matrix).max() > 1e-6 * scale:
                raise ValueError(f"{path}: projection {n} <Matrix> disagrees with its angles and distances "
                                 f"(max difference {np.abs(mine[n] - matrix).max():.3g})")
    try:
        return from_rtk(rows, shape, spacing, origin)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_rtk_geometry(path, geometry: Geometry, origin=None) -> RTKParameters:
    """Write an RTK XML geometry file (version 3, every parameter and the ``<Matrix>`` per
    view, as RTK's writer does); returns the parameters, whose ``spacing`` and ``origin`` the
    projection images must carry for RTK."""
    params = to_rtk(geometry, origin)
    matrices = rtk_matrices(params)
    root = ET.Element("RTKThreeDCircularGeometry", version="3")
    root.text = "\n"
    for n in range(geometry.n_views):
        proj = ET.SubElement(root, "Projection")
        for key, field in zip(_RTK_KEYS, _RTK_FIELDS):
            ET.SubElement(proj, key).text = repr(float(params[field][n]))
        ET.SubElement(proj, "Matrix").text = "\n" + "\n".join(" ".join(repr(float(x)) for x in row)
                                                             for row in matrices[n]) + "\n"
    ET.indent(root)
    text = '<?xml version="1.0"?>\n<!DOCTYPE RTKGEOMETRY>\n' + ET.tostring(root, encoding="unicode") + "\n"
    with atomic_write(path, "w") as f:
        f.write(text)
    return params


# -- projection-matrix text files ---------------------------------------------------------------------

def read_projection_matrices(path, shape, *, source_to_detector_mm=None, expected_count: int | None = None) -> Geometry:
    """Geometry from a text file of 3x4 projection matrices in pixel indices (``(i w, j w, w) =
    P (x, y, z, 1)``, column i, row j): 12 numbers per view, as 3 lines of 4 or one line of 12;
    ``#`` comments and blank lines ignored.  See :meth:`Geometry.from_matrices` for the free
    detector distance."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: file does not exist")
    numbers = []
    try:
        with open(path, encoding="utf-8-sig") as f:
            for number, line in enumerate(f, start=1):
                text = line.split("#", 1)[0].replace(",", " ").split()
                try:
                    numbers.extend(float(x) for x in text)
                except ValueError:
                    raise ValueError(f"{path} line {number}: expected numbers, got {line.strip()[:60]!r}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file (expected projection matrices)") from None
    if not numbers or len(numbers) % 12:
        raise ValueError(f"{path}: {len(numbers)} numbers, expected 12 per view (3x4 projection matrices)")
    P = np.array(numbers).reshape(-1, 3, 4)
    if expected_count is not None and P.shape[0] != expected_count:
        raise ValueError(f"{path}: {P.shape[0]} projection matrices, expected {expected_count} (one per image)")
    try:
        return Geometry.from_matrices(P, shape, source_to_detector_mm)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_projection_matrices(path, geometry: Geometry) -> None:
    """Write :meth:`Geometry.to_matrices` as text: per view a comment and 3 lines of 4 numbers."""
    P = _check_geometry(geometry).to_matrices()
    lines = [f"# 3x4 projection matrices, (i w, j w, w) = P (x, y, z, 1) in pixel indices (column i, row j) of a "
             f"{geometry.nu} x {geometry.nv} detector; x, y, z in mm"]
    for n, m in enumerate(P):
        lines.append(f"# view {n}")
        lines.extend(" ".join(repr(float(x)) for x in row) for row in m)
    with atomic_write(path, "w") as f:
        f.write("\n".join(lines) + "\n")


# -- TIGRE ---------------------------------------------------------------------------------------

def _get(geo, name, default=None):
    value = geo.get(name, default) if isinstance(geo, dict) else getattr(geo, name, default)
    return default if value is None else value


def _per_view(name, value, n, width):
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0 or (a.ndim == 1 and width > 1 and a.size == width):
        a = np.broadcast_to(a, (n, width) if width > 1 else (n,))
    elif a.ndim == 1 and width == 1:
        pass
    if width == 1:
        a = np.broadcast_to(a.reshape(-1), (n,)) if a.size in (1, n) else a
    if a.shape != ((n, width) if width > 1 else (n,)):
        raise ValueError(f"geo.{name}: expected {width if width > 1 else 'one'} value(s) per view for {n} views, "
                         f"got shape {np.shape(value)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"geo.{name}: holds NaN or Inf")
    return np.array(a)


def _rot_zyz(angles):
    alpha, theta, psi = angles[:, 0], angles[:, 1], angles[:, 2]
    return _rot_z(alpha) @ _rot_y(theta) @ _rot_z(psi)


def _rot_rpy(rot):
    yaw, pitch, roll = rot[:, 0], rot[:, 1], rot[:, 2]
    return _rot_z(roll) @ _rot_y(pitch) @ _rot_x(yaw)


def from_tigre(geo, angles=None) -> Geometry:
    """Geometry from a TIGRE ``geo`` (a ``tigre.geometry`` object or a dict with its Python
    attribute names and orders: ``DSD``, ``DSO`` (scalars or per view), ``nDetector = (nV, nU)``,
    ``dDetector = (dV, dU)``, ``offDetector`` ``(V, U)`` or per view, ``rotDetector`` ``(yaw,
    pitch, roll)`` rad, ``COR``) and its view ``angles`` (``(n,)`` rad, or ``(n, 3)`` ZYZ Euler
    angles; default ``geo.angles``).  TIGRE's projections ``(angles, nV, nU)`` are ours as they
    are; the row index runs along -z at zero tilt (``v`` points down).  ``offOrigin`` moves the
    image, not the scan: give it to the :class:`VolumeGrid` (refused here when non-zero)."""
    angles = _get(geo, "angles") if angles is None else angles
    if angles is None:
        raise ValueError("angles: none given and geo has no 'angles'")
    a = np.asarray(angles, dtype=np.float64)
    if a.ndim == 1:
        a = np.stack([a, np.zeros_like(a), np.zeros_like(a)], 1)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1 or not np.all(np.isfinite(a)):
        raise ValueError(f"angles: expected (n,) or (n, 3) finite angles in radians, got shape {np.shape(angles)}")
    n = a.shape[0]
    try:
        n_v, n_u = (int(x) for x in np.asarray(_get(geo, "nDetector")).reshape(2))
        d_v, d_u = (float(x) for x in np.asarray(_get(geo, "dDetector")).reshape(2))
        dsd = _per_view("DSD", _get(geo, "DSD"), n, 1)
        dso = _per_view("DSO", _get(geo, "DSO"), n, 1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"geo: expected DSD, DSO, nDetector (nV, nU) and dDetector (dV, dU) ({exc})") from None
    off = _per_view("offDetector", _get(geo, "offDetector", np.zeros(2)), n, 2)
    rot = _per_view("rotDetector", _get(geo, "rotDetector", np.zeros(3)), n, 3)
    cor = _per_view("COR", _get(geo, "COR", 0.0), n, 1)
    if np.any(np.asarray(_get(geo, "offOrigin", np.zeros(3)), dtype=np.float64) != 0):
        raise ValueError("geo.offOrigin: non-zero; it places the image, not the scan: build the VolumeGrid with it "
                         "(TIGRE's offOrigin is (z, y, x), the image centre) and pass geo without it")
    mode = _get(geo, "mode", "cone")
    if mode != "cone":
        raise ValueError(f"geo.mode: {mode!r}, expected 'cone'")
    E = _rot_zyz(a)
    D = _rot_rpy(rot)
    shift = np.stack([-cor * np.sin(a[:, 0]), cor * np.cos(a[:, 0]), np.zeros(n)], 1)
    zero = np.zeros(n)
    source = np.einsum("nij,nj->ni", E, np.stack([dso, zero, zero], 1)) + shift
    detector = np.einsum("nij,nj->ni", E, np.stack([dso - dsd, off[:, 1], off[:, 0]], 1)) + shift
    ED = E @ D
    return Geometry(source, detector, d_u * ED[:, :, 1], -d_v * ED[:, :, 2], (n_v, n_u))


def to_tigre(geometry: Geometry) -> dict:
    """A TIGRE ``geo`` dict (Python orders, see :func:`from_tigre`) with ``angles`` ``(n, 3)`` ZYZ
    (ψ = 0), per-view ``DSO``, ``DSD``, ``offDetector`` and ``rotDetector``: the inverse of
    :func:`from_tigre` for detectors with perpendicular axes and one pixel pitch."""
    g = _check_geometry(geometry)
    pitch = g.pixel_pitch_mm
    if np.abs(pitch - pitch[0]).max() > 1e-9 * pitch.max():
        raise ValueError("geometry: the pixel pitch varies between views; TIGRE has one dDetector")
    uh = g.u / pitch[:, :1]
    vh = g.v / pitch[:, 1:]
    skew = np.abs(np.einsum("ij,ij->i", uh, vh))
    if skew.max() > 1e-6:
        raise ValueError(f"geometry: detector axes u and v are not perpendicular in view {int(np.argmax(skew))}")
    dso = np.linalg.norm(g.source, axis=1)
    if np.any(dso <= 0):
        raise ValueError("geometry: a source at the isocentre")
    e = g.source / dso[:, None]
    # E e_x = Rz(alpha) Ry(theta) e_x = (cos a cos t, sin a cos t, -sin t) must be the source direction
    alpha = np.arctan2(e[:, 1], e[:, 0])
    theta = np.arcsin(-np.clip(e[:, 2], -1.0, 1.0))
    angles = np.stack([alpha, theta, np.zeros_like(alpha)], 1)
    E = _rot_zyz(angles)
    Et = np.swapaxes(E, 1, 2)
    d_rot = np.einsum("nij,nj->ni", Et, g.detector)
    u_rot = np.einsum("nij,nj->ni", Et, uh)
    v_rot = np.einsum("nij,nj->ni", Et, vh)
    # D e_y = u, D (-e_z) = v, D e_x = e_y x e_z mapped: u x (-v)
    D = np.stack([np.cross(u_rot, -v_rot), u_rot, -v_rot], axis=2)
    pitch_angle = np.arcsin(np.clip(-D[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(D[:, 2, 1], D[:, 2, 2])
    roll = np.arctan2(D[:, 1, 0], D[:, 0, 0])
    return {"mode": "cone", "DSO": dso, "DSD": dso - d_rot[:, 0], "nDetector": np.array([g.nv, g.nu]),
            "dDetector": np.array([pitch[0, 1], pitch[0, 0]]), "sDetector": np.array([g.nv * pitch[0, 1], g.nu * pitch[0, 0]]),
            "offDetector": np.stack([d_rot[:, 2], d_rot[:, 1]], 1), "rotDetector": np.stack([yaw, pitch_angle, roll], 1),
            "COR": np.zeros(g.n_views), "offOrigin": np.zeros(3), "angles": angles}
