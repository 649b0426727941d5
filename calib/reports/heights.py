"""The configurations of a run by height, for the reports' one-panel-per-height figures (the
acceptance report's error maps and field correction, the diagnosis' pose-error map)."""

from __future__ import annotations

import numpy as np

HEIGHT_GAP_M = 0.002  # heights closer than this are one plane of the plan (tracker noise apart)
#: a "plane" thicker than this is heights spread everywhere, chained by small gaps: bands then
PLANE_MAX_SPAN_M = 0.005


def height_groups(z: np.ndarray, most: int, bands: int | None = None
                  ) -> tuple[list[np.ndarray], list[str], np.ndarray]:
    """Frames grouped by height ``z`` (m): one group per plane of the plan (heights within
    :data:`HEIGHT_GAP_M` of each other, none thicker than :data:`PLANE_MAX_SPAN_M`) when there
    are at most ``most``, else ``bands`` (default ``most``) bands of about equal count; their
    titles and mean heights (m)."""
    z = np.asarray(z, dtype=float)
    order = np.argsort(z, kind="stable")
    cuts = np.flatnonzero(np.diff(z[order]) > HEIGHT_GAP_M) + 1
    planes = np.split(order, cuts)
    if len(planes) <= most and all(np.ptp(z[g]) <= PLANE_MAX_SPAN_M for g in planes):
        groups = [np.sort(g) for g in planes]
        titles = [f"z ≈ {z[g].mean() * 1e3:.0f} mm" for g in groups]
    else:
        k = most if bands is None else bands
        edges = np.quantile(z, np.linspace(0, 1, k + 1))
        idx = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, k - 1)
        keep = [b for b in range(k) if (idx == b).any()]
        groups = [np.flatnonzero(idx == b) for b in keep]
        titles = [f"z {edges[b] * 1e3:.0f}–{edges[b + 1] * 1e3:.0f} mm" for b in keep]
    return groups, titles, np.array([z[g].mean() for g in groups])
