"""Trajectory constraints: the Arc and Fuzzy features of a path, for a batch (docs/language.md).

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

#: The 26 direction classes (docs/language.md, "Fuzzy"): 1-based there, 0-based here.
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
# a straight path: the projected scatter's determinant below this times its trace squared
# (its second principal variance negligible against its first)
STRAIGHT = 1e-12

STAT_SHAPES = {  # the running sums kept per environment
    "count": (),
    "first": (3,),
    "last": (3,),  # relative to first
    "s1": (3,),
    "s2": (3, 3),
    "s3": (3, 3, 3),
    "cross": (3,),
}


def _offsets() -> tuple[dict[str, int], int]:
    at, out = 0, {}
    for name, shape in STAT_SHAPES.items():
        out[name] = at
        at += int(np.prod(shape, dtype=np.int64))
    return out, at


#: where each running sum starts in a path's columns laid one after the other, and their
#: width: the compiled executor keeps a path as one column range
STAT_OFFSETS, STAT_WIDTH = _offsets()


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
    `centre` (absolute), `radius`, `angle` (degrees) and `length`.

    Centring commutes with projecting on the plane, so the circle comes from the 3-D central
    moments contracted with the plane's axes and projector: a few batched products instead of
    one small operation per projected moment (what a tick costs at small N)."""
    n = stats["count"]
    safe_n = np.maximum(n, 1.0)
    mu = stats["s1"] / safe_n[:, None]  # the centroid, relative to the first point
    s2, last = stats["s2"], stats["last"]
    m2 = s2 - safe_n[:, None, None] * mu[:, :, None] * mu[:, None, :]
    normal, axes = _plane(m2, last)  # axes (n, 2, 3): u, v; plane coordinates are axes @ q
    u, v = axes[:, 0], axes[:, 1]
    proj = _EYE - normal[:, :, None] * normal[:, None, :]  # onto the plane: axes.T @ axes
    # Kasa circle about the centroid, in centred plane coordinates (no linear terms):
    # M [a, b] = r with M the projected scatter and r_a = -sum_b C3_abb, where C3 are the
    # central third moments: sum_jk C3_ijk P_jk = s3.P - mu (s2.P - 2 n mu.P.mu) - 2 s2 P mu
    p_mu = (proj @ mu[:, :, None])[:, :, 0]
    s2p = np.add.reduce((s2 * proj).reshape(-1, 9), axis=1)
    w = (
        (stats["s3"].reshape(-1, 3, 9) @ proj.reshape(-1, 9, 1))[:, :, 0]
        - mu * (s2p - 2.0 * n * _dot(mu, p_mu))[:, None]
        - 2.0 * (s2 @ p_mu[:, :, None])[:, :, 0]
    )
    r = -(axes @ w[:, :, None])  # (n, 2, 1)
    scatter = axes @ m2 @ axes.transpose(0, 2, 1)  # (n, 2, 2)
    suu, suv, svv = scatter[:, 0, 0], scatter[:, 0, 1], scatter[:, 1, 1]
    det, trace = suu * svv - suv * suv, suu + svv
    # not straight: in the plane of the two largest principal axes, the determinant is their
    # variances' product and the trace their sum (accurate whichever eigen-solver gave the
    # plane; the closed form's eigenvalues alone are not, to 1e-12)
    ok = det > STRAIGHT * trace * trace
    det = np.where(ok, det, 1.0)
    # the centre -M^-1 r / 2, with M^-1 = (trace I - M) / det for a 2x2 M
    c2 = ((scatter @ r)[:, :, 0] - trace[:, None] * r[:, :, 0]) / (2.0 * det[:, None])
    radius = np.sqrt(np.maximum(_dot(c2, c2) + trace / safe_n, 0.0))
    # the angle swept from the first to the last point about the centre, both in plane
    # coordinates relative to it (the first point is the origin)
    first = -(axes @ mu[:, :, None])[:, :, 0] - c2
    end = (axes @ last[:, :, None])[:, :, 0] + first
    phi = np.degrees(
        np.arctan2(
            first[:, 0] * end[:, 1] - first[:, 1] * end[:, 0],
            first[:, 0] * end[:, 0] + first[:, 1] * end[:, 1],
        )
    )
    centre = mu + (c2[:, None, :] @ axes)[:, 0]  # relative to the first point
    turned = _dot(stats["cross"] + _cross(last, centre), normal)
    estimate = np.degrees(turned / np.maximum(radius * radius, 1e-300))
    turns = np.rint((estimate - phi) / 360.0)  # the candidate phi + 360 k nearest the estimate
    angle = phi + 360.0 * np.minimum(np.maximum(turns, -1.0), 1.0)
    angle = np.minimum(np.maximum(angle, -359.999999), 359.999999)
    return {
        "normal": normal,
        "u": u,
        "v": v,
        "centre": stats["first"] + centre,
        "radius": np.where(ok, radius, np.inf),
        "angle": np.where(ok, angle, 0.0),
        "length": np.sqrt(_dot(last, last)),
    }


_EYE, _X = np.eye(3), np.array([1.0, 0.0, 0.0])
_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (n, 3) arrays (np.cross has a large per-call overhead)."""
    return a[:, _NEXT] * b[:, _AFTER] - a[:, _AFTER] * b[:, _NEXT]


EIGH_ROWS = 128  # up to this many rows a LAPACK call is faster than the closed form
CLOSED_FORM_GAP = 1e-3  # beyond: rows whose middle eigenvalue is below this of the largest


def _plane(m2: np.ndarray, last: np.ndarray):
    """The least-squares plane of each path from its scatter matrix `m2` (n, 3, 3): the
    singular vector of the centred points with the smallest singular value, i.e. the
    eigenvector of `m2` with the smallest eigenvalue. Returns the normal (oriented as
    docs/language.md says) and the in-plane axes (n, 2, 3): u (towards the last point) and
    v = normal x u."""
    if len(m2) <= EIGH_ROWS:  # few rows: one batched LAPACK call has the least overhead
        normal = np.linalg.eigh(m2)[1][:, :, 0]  # eigenvalues ascending
    else:
        normal, middle, largest = _smallest_eigenvector(m2)
        # the closed form's eigenvalues are good to about 1e-9 of the largest, so its normal
        # is poor where the two smallest are close (nearly straight paths, short arcs of
        # large radius): those rows go to LAPACK, and a large batch fits as each path alone
        poor = np.flatnonzero(middle < CLOSED_FORM_GAP * largest)
        if len(poor):
            normal[poor] = np.linalg.eigh(m2[poor])[1][:, :, 0]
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
        _X,
    )
    axes = np.empty((len(u), 2, 3))
    axes[:, 0], axes[:, 1] = u, _cross(normal, u)
    return normal, axes


def _smallest_eigenvector(m2: np.ndarray):
    """(eigenvector of the smallest eigenvalue, the middle and the largest eigenvalue) of
    symmetric 3x3 matrices in closed form: several times faster than a batched LAPACK call on
    thousands of rows."""
    a00, a11, a22 = m2[:, 0, 0], m2[:, 1, 1], m2[:, 2, 2]
    a01, a02, a12 = m2[:, 0, 1], m2[:, 0, 2], m2[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1) / 6.0)
    safe_p = np.where(p > 0, p, 1.0)
    b = (m2 - q[:, None, None] * _EYE) / safe_p[:, None, None]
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
    shifted = m2 - smallest[:, None, None] * _EYE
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
    norm = np.sqrt(_dot(direction, direction))[:, None]
    unit = direction / np.where(norm > 0, norm, 1.0)
    cos = np.minimum(np.maximum(unit @ UNIT_CLASSES[classes].T, -1.0), 1.0)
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
        for value, (op, bound) in zip(
            (found["angle"], found["radius"], found["length"]), arc, strict=True
        ):
            ok &= _OPS[op](value, bound)
    if fuzzy is not None:
        for op, columns, values in _membership_bounds(fuzzy):
            degree = fuzzy_membership(found["direction"], columns)
            ok &= _OPS[op](degree, values).all(axis=1)
    true[rows] = ok
    false[rows] = ~ok
    return true, false
