"""Trajectory constraints (SPEC 4.2): the Arc and Fuzzy features of a path, for a batch.

A FUZZY:: observation keeps, per environment, the path of a 3-D field during the interval of
the step being diagnosed. It keeps it as running sums (count, first point, moments up to the
third order about the first point, and the sum of cross products of successive points) rather
than as the points themselves: that is constant memory and constant time per tick whatever the
length of the path, and it is enough to compute exactly what a fit over all points gives:

- the plane: the singular vectors of the centred points (the eigenvectors of their scatter
  matrix), the normal oriented with positive z (for a vertical plane positive x, then y);
- the circle: the least-squares (Kasa) circle of the points projected on the plane;
- the swept angle: from the first to the last point about the fitted centre, counter-clockwise
  positive as seen from the normal's side, the turn direction and the number of turns taken
  from the path's accumulated cross products; the radius is infinite for a straight path;
- the linear distance from the first to the last point, and the movement direction's
  membership (0..100) in the 26 direction classes, with scikit-fuzzy's triangular function of
  the angle between the direction and each class vector.
"""

from __future__ import annotations

import numpy as np
import skfuzzy

#: The direction classes of SPEC 4.2, 1-based in the spec, 0-based here.
CLASSES = np.array([
    (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
    (1, 1, 0), (-1, 1, 0), (1, -1, 0), (-1, -1, 0),
    (1, 0, 1), (-1, 0, 1), (0, 1, 1), (0, -1, 1), (1, 0, -1), (-1, 0, -1), (0, 1, -1),
    (0, -1, -1),
    (1, 1, 1), (-1, 1, 1), (1, -1, 1), (-1, -1, 1), (1, 1, -1), (-1, 1, -1), (1, -1, -1),
    (-1, -1, -1),
], dtype=np.float64)
UNIT_CLASSES = CLASSES / np.linalg.norm(CLASSES, axis=1, keepdims=True)
MEMBERSHIP = (0.0, 0.0, 45.0)  # skfuzzy.trimf corners, degrees
STRAIGHT = 1e-12  # second over first principal variance below this: a straight path

STAT_SHAPES = {  # the running sums kept per environment
    "count": (),
    "first": (3,),
    "last": (3,),  # relative to first
    "s1": (3,),
    "s2": (3, 3),
    "s3": (3, 3, 3),
    "cross": (3,),
}


def empty_stats(n: int) -> dict[str, np.ndarray]:
    return {k: np.zeros((n,) + s) for k, s in STAT_SHAPES.items()}


def add_points(stats: dict, points: np.ndarray, mask: np.ndarray, restart: np.ndarray) -> dict:
    """The sums after appending `points` (n, 3) on the rows of `mask`; `restart` rows begin a
    new path first. Points with a missing coordinate are not appended."""
    mask = mask & np.isfinite(points).all(axis=1)
    out = {k: np.where(_rows(restart, v), 0.0, v) for k, v in stats.items()}
    if not mask.any():
        return out
    count = out["count"]
    starting = mask & (count == 0)
    first = np.where(starting[:, None], points, out["first"])
    q = np.where(mask[:, None], points - first, 0.0)
    m = mask.astype(np.float64)
    out["first"] = first
    out["cross"] = out["cross"] + np.cross(out["last"], q) * m[:, None]
    out["last"] = np.where(mask[:, None], q, out["last"])
    out["count"] = count + m
    out["s1"] = out["s1"] + q
    out["s2"] = out["s2"] + q[:, :, None] * q[:, None, :]
    out["s3"] = out["s3"] + q[:, :, None, None] * q[:, None, :, None] * q[:, None, None, :]
    return out


def stats_of_path(points: np.ndarray) -> dict:
    """The sums of one path (k, 3), as a batch of one (for tests and figures)."""
    stats = empty_stats(1)
    for p in np.asarray(points, dtype=np.float64):
        stats = add_points(stats, p[None], np.array([True]), np.array([False]))
    return stats


def _rows(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape(mask.shape + (1,) * (like.ndim - 1))


def arc_features(stats: dict):
    """(angle in degrees, radius in m, linear distance in m) per row; NaN where undefined."""
    n = stats["count"]
    safe_n = np.maximum(n, 1.0)
    mu = stats["s1"] / safe_n[:, None]
    m2 = stats["s2"] - safe_n[:, None, None] * mu[:, :, None] * mu[:, None, :]
    # third central moment tensor from the raw ones
    s2, s3 = stats["s2"], stats["s3"]
    t3 = (s3
          - np.einsum("ni,njk->nijk", mu, s2) - np.einsum("nj,nik->nijk", mu, s2)
          - np.einsum("nk,nij->nijk", mu, s2)
          + 2.0 * safe_n[:, None, None, None] * np.einsum("ni,nj,nk->nijk", mu, mu, mu))
    variances, vectors = np.linalg.eigh(m2)  # ascending; the SVD of the centred points
    normal = vectors[:, :, 0]
    u = vectors[:, :, 2]
    flip = (normal[:, 2] < -1e-12) | ((np.abs(normal[:, 2]) <= 1e-12) & (
        (normal[:, 0] < -1e-12) | ((np.abs(normal[:, 0]) <= 1e-12) & (normal[:, 1] < 0))))
    normal = np.where(flip[:, None], -normal, normal)
    v = np.cross(normal, u)
    top = np.maximum(variances[:, 2], 1e-300)
    straight = variances[:, 1] <= STRAIGHT * top
    # Kasa circle in plane coordinates (centred, so the linear terms vanish)
    suu = np.einsum("nij,ni,nj->n", m2, u, u)
    suv = np.einsum("nij,ni,nj->n", m2, u, v)
    svv = np.einsum("nij,ni,nj->n", m2, v, v)
    suuu = np.einsum("nijk,ni,nj,nk->n", t3, u, u, u)
    suvv = np.einsum("nijk,ni,nj,nk->n", t3, u, v, v)
    suuv = np.einsum("nijk,ni,nj,nk->n", t3, u, u, v)
    svvv = np.einsum("nijk,ni,nj,nk->n", t3, v, v, v)
    det = suu * svv - suv * suv
    ok = ~straight & (np.abs(det) > 0)
    det = np.where(ok, det, 1.0)
    r1, r2 = -(suuu + suvv), -(suuv + svvv)
    a = (svv * r1 - suv * r2) / det
    b = (suu * r2 - suv * r1) / det
    c = -(suu + svv) / safe_n
    cx, cy = -a / 2.0, -b / 2.0
    radius = np.sqrt(np.maximum(cx * cx + cy * cy - c, 0.0))
    # the angle swept from the first to the last point about the centre
    last = stats["last"]
    first_u, first_v = -np.einsum("ni,ni->n", mu, u) - cx, -np.einsum("ni,ni->n", mu, v) - cy
    d_last = last - mu
    last_u = np.einsum("ni,ni->n", d_last, u) - cx
    last_v = np.einsum("ni,ni->n", d_last, v) - cy
    phi = np.degrees(np.arctan2(first_u * last_v - first_v * last_u,
                                first_u * last_u + first_v * last_v))
    centre = mu + cx[:, None] * u + cy[:, None] * v  # relative to the first point
    turned = np.einsum("ni,ni->n", stats["cross"] + np.cross(last, centre), normal)
    estimate = np.degrees(turned / np.maximum(radius * radius, 1e-300))
    candidates = phi[:, None] + np.array([-360.0, 0.0, 360.0])
    pick = np.argmin(np.abs(candidates - estimate[:, None]), axis=1)
    angle = np.clip(candidates[np.arange(len(pick)), pick], -359.999999, 359.999999)
    angle = np.where(ok, angle, 0.0)
    radius = np.where(ok, radius, np.inf)
    length = np.linalg.norm(last, axis=1)
    return angle, radius, length


def fuzzy_membership(direction: np.ndarray) -> np.ndarray:
    """(n, 26) degrees 0..100 of each direction's membership in the 26 classes."""
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    unit = direction / np.where(norm > 0, norm, 1.0)
    cos = np.clip(unit @ UNIT_CLASSES.T, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return 100.0 * skfuzzy.trimf(angle.ravel(), list(MEMBERSHIP)).reshape(angle.shape)


_OPS = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal,
        "==": np.equal, "!=": np.not_equal}


def holds(value: np.ndarray, bounds) -> np.ndarray:
    out = np.ones(value.shape, dtype=bool)
    for op, bound in bounds:
        out &= _OPS[op](value, bound)
    return out


def evaluate(stats: dict, arc, fuzzy, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """Known-true and known-false masks of `Arc(...)`/`Fuzzy(...)` for every row."""
    n = len(stats["count"])
    true, false = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    length = np.linalg.norm(stats["last"], axis=1)
    known = (stats["count"] >= 3) & (length >= epsilon)
    rows = np.flatnonzero(known)
    if not len(rows):
        return true, false
    sub = {k: v[rows] for k, v in stats.items()}
    ok = np.ones(len(rows), dtype=bool)
    if arc is not None:
        angle, radius, dist = arc_features(sub)
        ok &= holds(angle, [arc[0]]) & holds(radius, [arc[1]]) & holds(dist, [arc[2]])
    if fuzzy is not None:
        degree = fuzzy_membership(sub["last"])
        for k, bounds in enumerate(fuzzy):
            ok &= holds(degree[:, k], bounds)
    true[rows] = ok
    false[rows] = ~ok
    return true, false
