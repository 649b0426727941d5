"""The field of a magnet of finite size: its real geometry through magpylib.

One builder for every place that needs more than the point dipole (the simulated plant, the
diagnosis' ``finite_size`` effect): a ring, a cylinder, or a stack of ``count`` equal
elements end to end along the magnetisation axis, centred on the magnet centre, uniformly
polarised at the grade's remanence. Far from the magnet its field tends to the point dipole
of :mod:`pirnet.dipole` with the magnet's nominal moment (remanence × volume / µ0).
"""

from __future__ import annotations

import numpy as np

from .geometry import MagnetSpec
from .pose import axis_to_quat

#: shapes magpylib builds here; others (sphere, cuboid, dipole) are left to the point dipole
FINITE_SHAPES = ("ring", "cylinder", "stack")


def has_finite_model(magnet: MagnetSpec) -> bool:
    return magnet.shape in FINITE_SHAPES


def finite_magnet_field(magnet: MagnetSpec, poses: np.ndarray, points: np.ndarray,
                        polarization_scale: float = 1.0) -> np.ndarray:
    """Field (T) at ``points`` (K, 3) of the magnet at ``poses`` (..., 6: centre, unit axis),
    shape ``poses.shape[:-1] + points.shape``; the polarisation is the remanence times
    ``polarization_scale``. The roll about the axis does not matter (the shapes are solids
    of revolution)."""
    if not has_finite_model(magnet):
        raise ValueError(f"no finite-size model for a {magnet.shape!r} magnet (only {', '.join(FINITE_SHAPES)})")
    import magpylib as magpy
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    flat = poses.reshape(-1, 6)
    rot = Rotation.from_quat(axis_to_quat(flat[:, 3:6]), scalar_first=True)
    r_in, r_out, h = magnet.inner_diameter_m / 2, magnet.outer_diameter_m / 2, magnet.length_m
    polarization = (0.0, 0.0, magnet.remanence * polarization_scale)
    B = np.zeros((flat.shape[0], points.shape[0], 3))
    for k in range(magnet.count):
        zc = (k - (magnet.count - 1) / 2) * h
        src: magpy.magnet.CylinderSegment | magpy.magnet.Cylinder
        if r_in > 0:
            src = magpy.magnet.CylinderSegment(polarization=polarization, dimension=(r_in, r_out, h, 0, 360))
        else:
            src = magpy.magnet.Cylinder(polarization=polarization, dimension=(2 * r_out, h))
        src.position = flat[:, :3] + rot.apply([0.0, 0.0, zc])
        src.orientation = rot
        B += np.asarray(src.getB(points), float).reshape(B.shape)
    return B.reshape(poses.shape[:-1] + points.shape)
