"""Trajectory constraints (SPEC 4.2): the Arc and Fuzzy features of a path, for a batch.

A FUZZY:: observation keeps, per environment, the path of a 3-D field during the interval of
the step being diagnosed. It keeps it as running sums (count, first point, moments up to the
third order about the first point, and the sum of cross products of successive points) rather
than as the points themselves: that is constant memory and constant time per tick whatever the
length of the path, and it is enough to compute exactly what a fit over all points gives:

- the plane: the least-squares plane, whose normal is the singular vector of the centred
  points with the smallest singular value, oriented with positive z (for a vertical plane
  positive x, then y);
- the circle: the least-squares (Kasa) circle of the points projected on the plane;
- the swept angle: from the first to the last point about the fitted centre, counter-clockwise
  positive as seen from the normal's side, the turn direction and the number of turns taken
  from the path's accumulated cross products; the radius is infinite for a straight path;
- the linear distance from the first to the last point, and the movement direction's
  membership (0..100) in the 26 direction classes, with scikit-fuzzy's triangular function of
  the angle between the direction and each class vector.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import skfuzzy

#: The direction classes of SPEC 4.2, 1-based in the spec, 0-based here.
CLASSES = np.array(
    [
        (1, 0, 0),
        (-1, 0, 0),
        (0, 1, 0),
        (0, -1, 0),
        (0, 0, 1),
        (0, 0, -1),
        (1, 1, 0),
        (-1, 1, 0),
        (1, -1, 0),
        (-1, -1, 0),
        (1, 0, 1),
        (-1, 0, 1),
        (0, 1, 1),
        (0, -1, 1),
        (1, 0, -1),
        (-1, 0, -1),
        (0, 1, -1),
        (0, -1, -1),
        (1, 1, 1),
        (-1, 1, 1),
        (1, -1, 1),
        (-1, -1, 1),
        (1, 1, -1),
        (-1, 1, -1),
        (1, -1, -1),
        (-1, -1, -1),
    ],
    dtype=np.float64,
)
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
    out = dict(stats)
    reset = np.flatnonzero(restart)
    if len(reset):
        for k, v in stats.items():
            out[k] = v.copy()
            out[k][reset] = 0.0
    rows = np.flatnonzero(mask & np.isfinite(points).all(axis=1))
    if not len(rows):
        return out
    sub = {k: v[rows] for k, v in out.items()}
    p = points[rows]
    first = np.where((sub["count"] == 0)[:, None], p, sub["first"])
    q = p - first
    sub["first"] = first
    sub["cross"] = sub["cross"] + _cross(sub["last"], q)
    sub["last"] = q
    sub["count"] = sub["count"] + 1.0
    sub["s1"] = sub["s1"] + q
    qq = q[:, :, None] * q[:, None, :]
    sub["s2"] = sub["s2"] + qq
    sub["s3"] = sub["s3"] + qq[:, :, :, None] * q[:, None, None, :]
    for k, v in sub.items():
        arr = out[k] = out[k].copy() if out[k] is stats[k] else out[k]
        arr[rows] = v
    return out


def stats_of_path(points: np.ndarray) -> dict:
    """The sums of one path (k, 3), as a batch of one (for tests and figures)."""
    stats = empty_stats(1)
    for p in np.asarray(points, dtype=np.float64):
        stats = add_points(stats, p[None], np.array([True]), np.array([False]))
    return stats


def arc_features(stats: dict):
    """(angle in degrees, radius in m, linear distance in m) per row."""
    found = fit(stats)
    return found["angle"], found["radius"], found["length"]


def fit(stats: dict) -> dict:
    """The fitted plane and circle of each row's path: `normal`, `u`, `v` (the plane's axes),
    `centre` (absolute), `radius`, `angle` (degrees) and `length`."""
    n = stats["count"]
    safe_n = np.maximum(n, 1.0)
    mu = stats["s1"] / safe_n[:, None]
    s2 = stats["s2"]
    m2 = s2 - safe_n[:, None, None] * mu[:, :, None] * mu[:, None, :]
    normal, u, v, straight = _plane(m2, stats["last"])
    # plane coordinates a = q.u, b = q.v: raw sums of their products up to the third order
    s3u = (stats["s3"].reshape(-1, 9, 3) @ u[:, :, None]).reshape(-1, 3, 3)
    s3v = (stats["s3"].reshape(-1, 9, 3) @ v[:, :, None]).reshape(-1, 3, 3)
    s2u, s2v = (s2 @ u[:, :, None])[:, :, 0], (s2 @ v[:, :, None])[:, :, 0]
    s2uu, s2uv, s2vv = _dot(s2u, u), _dot(s2u, v), _dot(s2v, v)
    s3uuu, s3uuv = _dot((s3u @ u[:, :, None])[:, :, 0], u), _dot((s3u @ v[:, :, None])[:, :, 0], u)
    s3uvv, s3vvv = _dot((s3v @ v[:, :, None])[:, :, 0], u), _dot((s3v @ v[:, :, None])[:, :, 0], v)
    al, be = _dot(mu, u), _dot(mu, v)  # the centroid in plane coordinates
    # central moments of the projected points
    suu, suv, svv = s2uu - n * al * al, s2uv - n * al * be, s2vv - n * be * be
    suuu = s3uuu - 3 * al * s2uu + 2 * n * al**3
    suuv = s3uuv - 2 * al * s2uv - be * s2uu + 2 * n * al * al * be
    suvv = s3uvv - be * 2 * s2uv - al * s2vv + 2 * n * al * be * be
    svvv = s3vvv - 3 * be * s2vv + 2 * n * be**3
    # Kasa circle about the centroid (centred coordinates: the linear terms vanish)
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
    first_u, first_v = -al - cx, -be - cy
    last_u, last_v = _dot(last, u) - al - cx, _dot(last, v) - be - cy
    phi = np.degrees(
        np.arctan2(first_u * last_v - first_v * last_u, first_u * last_u + first_v * last_v)
    )
    centre = mu + cx[:, None] * u + cy[:, None] * v  # relative to the first point
    turned = _dot(stats["cross"] + _cross(last, centre), normal)
    estimate = np.degrees(turned / np.maximum(radius * radius, 1e-300))
    candidates = phi[:, None] + np.array([-360.0, 0.0, 360.0])
    pick = np.argmin(np.abs(candidates - estimate[:, None]), axis=1)
    angle = np.clip(candidates[np.arange(len(pick)), pick], -359.999999, 359.999999)
    return {
        "normal": normal,
        "u": u,
        "v": v,
        "centre": stats["first"] + centre,
        "radius": np.where(ok, radius, np.inf),
        "angle": np.where(ok, angle, 0.0),
        "length": np.sqrt(_dot(last, last)),
    }


_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (n, 3) arrays (np.cross has a large per-call overhead)."""
    return a[:, _NEXT] * b[:, _AFTER] - a[:, _AFTER] * b[:, _NEXT]


EIGH_ROWS = 128  # up to this many rows a LAPACK call is faster than the closed form


def _plane(m2: np.ndarray, last: np.ndarray):
    """The least-squares plane of each path from its scatter matrix `m2` (n, 3, 3): the
    singular vector of the centred points with the smallest singular value, i.e. the
    eigenvector of `m2` with the smallest eigenvalue. Returns the normal (oriented as SPEC 4.2
    says), in-plane axes u (towards the last point) and v = normal x u, and whether the path
    is straight (its second principal variance negligible against the first)."""
    if len(m2) <= EIGH_ROWS:  # few rows: one batched LAPACK call has the least overhead
        eigenvalues, vectors = np.linalg.eigh(m2)  # ascending
        normal, middle, largest = vectors[:, :, 0], eigenvalues[:, 1], eigenvalues[:, 2]
    else:
        normal, middle, largest = _smallest_eigenvector(m2)
    straight = middle <= STRAIGHT * np.maximum(largest, 1e-300)
    flip = (normal[:, 2] < -1e-12) | (
        (np.abs(normal[:, 2]) <= 1e-12)
        & ((normal[:, 0] < -1e-12) | ((np.abs(normal[:, 0]) <= 1e-12) & (normal[:, 1] < 0)))
    )
    normal = np.where(flip[:, None], -normal, normal)
    u = last - _dot(last, normal)[:, None] * normal
    u_norm = np.sqrt(_dot(u, u))
    u = np.where(
        (u_norm > 0)[:, None],
        u / np.where(u_norm > 0, u_norm, 1.0)[:, None],
        np.array([1.0, 0.0, 0.0]),
    )
    return normal, u, _cross(normal, u), straight


def _smallest_eigenvector(m2: np.ndarray):
    """(eigenvector of the smallest eigenvalue, the middle and the largest eigenvalue) of
    symmetric 3x3 matrices in closed form: an order of magnitude faster than a batched LAPACK
    call on thousands of rows."""
    a00, a11, a22 = m2[:, 0, 0], m2[:, 1, 1], m2[:, 2, 2]
    a01, a02, a12 = m2[:, 0, 1], m2[:, 0, 2], m2[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1) / 6.0)
    safe_p = np.where(p > 0, p, 1.0)
    b = (m2 - q[:, None, None] * np.eye(3)) / safe_p[:, None, None]
    det_b = (
        b[:, 0, 0] * (b[:, 1, 1] * b[:, 2, 2] - b[:, 1, 2] * b[:, 2, 1])
        - b[:, 0, 1] * (b[:, 1, 0] * b[:, 2, 2] - b[:, 1, 2] * b[:, 2, 0])
        + b[:, 0, 2] * (b[:, 1, 0] * b[:, 2, 1] - b[:, 1, 1] * b[:, 2, 0])
    )
    phi = np.arccos(np.clip(det_b / 2.0, -1.0, 1.0)) / 3.0
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    middle = 3.0 * q - largest - smallest
    # the null vector of (m2 - smallest I): the largest cross product of two of its rows
    shifted = m2 - smallest[:, None, None] * np.eye(3)
    crosses = np.stack(
        [
            _cross(shifted[:, 0], shifted[:, 1]),
            _cross(shifted[:, 0], shifted[:, 2]),
            _cross(shifted[:, 1], shifted[:, 2]),
        ],
        axis=1,
    )
    size = np.einsum("nki,nki->nk", crosses, crosses)
    best = crosses[np.arange(len(size)), np.argmax(size, axis=1)]
    norm = np.sqrt(np.max(size, axis=1))
    normal = np.where(
        (norm > 0)[:, None],
        best / np.where(norm > 0, norm, 1.0)[:, None],
        np.array([0.0, 0.0, 1.0]),
    )
    return normal, middle, largest


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.add.reduce(a * b, axis=1)  # (the ufunc itself: no Python wrapper per call)


def fuzzy_membership(direction: np.ndarray, classes=slice(None)) -> np.ndarray:
    """(n, k) degrees 0..100 of each direction's membership in the 26 classes (or in the
    0-based `classes` given)."""
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    unit = direction / np.where(norm > 0, norm, 1.0)
    cos = np.clip(unit @ UNIT_CLASSES[classes].T, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return 100.0 * skfuzzy.trimf(angle.ravel(), list(MEMBERSHIP)).reshape(angle.shape)


_OPS = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
    "==": np.equal,
    "!=": np.not_equal,
}


def holds(value: np.ndarray, bounds) -> np.ndarray:
    out = np.ones(value.shape, dtype=bool)
    for op, bound in bounds:
        out &= _OPS[op](value, bound)
    return out


def features(stats: dict, epsilon: float) -> dict:
    """Everything trajectory constraints compare, for the rows whose path is long enough:
    `rows` (their indices), `angle`, `radius`, `length`, `direction`; and `n`."""
    length = np.sqrt(_dot(stats["last"], stats["last"]))
    rows = np.flatnonzero((stats["count"] >= 3) & (length >= epsilon))
    out = {"n": len(length), "rows": rows}
    if len(rows):
        found = fit({k: v[rows] for k, v in stats.items()})
        out.update(
            angle=found["angle"],
            radius=found["radius"],
            length=found["length"],
            direction=stats["last"][rows],
        )
    return out


@lru_cache(maxsize=256)
def _membership_bounds(fuzzy) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The bounds of a Fuzzy(...) grouped by operator, without those every degree in 0..100
    meets (`>= 0`, `<= 100`, ...): (op, class columns, bound values)."""
    always = {
        ">=": lambda v: v <= 0,
        ">": lambda v: v < 0,
        "<=": lambda v: v >= 100,
        "<": lambda v: v > 100,
    }
    groups: dict[str, list[tuple[int, float]]] = {}
    for k, bounds in enumerate(fuzzy):
        for op, value in bounds:
            if not always.get(op, lambda v: False)(value):
                groups.setdefault(op, []).append((k, value))
    return [
        (op, np.array([k for k, _ in items]), np.array([v for _, v in items]))
        for op, items in groups.items()
    ]


def evaluate(found: dict, arc, fuzzy) -> tuple[np.ndarray, np.ndarray]:
    """Known-true and known-false masks of `Arc(...)`/`Fuzzy(...)` for every row; rows whose
    path has fewer than 3 points or is shorter than epsilon are unknown (neither)."""
    true, false = np.zeros(found["n"], dtype=bool), np.zeros(found["n"], dtype=bool)
    rows = found["rows"]
    if not len(rows):
        return true, false
    ok = np.ones(len(rows), dtype=bool)
    if arc is not None:
        for value, bound in zip(
            (found["angle"], found["radius"], found["length"]), arc, strict=True
        ):
            ok &= holds(value, [bound])
    if fuzzy is not None:
        for op, columns, values in _membership_bounds(fuzzy):
            degree = fuzzy_membership(found["direction"], columns)
            ok &= _OPS[op](degree, values).all(axis=1)
    true[rows] = ok
    false[rows] = ~ok
    return true, false
