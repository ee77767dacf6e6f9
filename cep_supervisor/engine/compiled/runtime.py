"""What the generated kernels call: scalar helpers with the numpy executor's semantics (NaN as
missing data, division by zero as missing), a FUZZY path's running sums, and the fit of one
path (the plane by a fixed-size Jacobi eigen-solver, the Kasa circle, the swept angle), as
`trajectory.py` fits a batch of them."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .. import trajectory as T

NAN = math.nan
INF = math.inf
STRAIGHT = T.STRAIGHT
TO_DEGREES = 180.0 / math.pi
# a path's running sums: one column range, each sum at its offset (trajectory.STAT_SHAPES)
PATH_WIDTH = T.STAT_WIDTH
_COUNT, _FIRST, _LAST = T.STAT_OFFSETS["count"], T.STAT_OFFSETS["first"], T.STAT_OFFSETS["last"]
_S1 = T.STAT_OFFSETS["s1"]
_S2, _S3, _CROSS = T.STAT_OFFSETS["s2"], T.STAT_OFFSETS["s3"], T.STAT_OFFSETS["cross"]

_OPTS = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_OPTS)
def fin(x):
    """A field's value: infinities are missing data."""
    return x if x - x == 0.0 else NAN


@njit(**_OPTS)
def isfin(x):
    return x - x == 0.0


@njit(**_OPTS)
def minimum(a, b):
    """numpy.minimum: NaN if either is."""
    if a != a or b != b:
        return NAN
    return a if a <= b else b


@njit(**_OPTS)
def maximum(a, b):
    if a != a or b != b:
        return NAN
    return a if a >= b else b


@njit(**_OPTS)
def divide(a, b):
    """a / b, missing where b is 0."""
    return a / b if b != 0.0 else NAN


@njit(**_OPTS)
def sqrt_(x):
    return math.sqrt(x) if x >= 0.0 else NAN


@njit(**_OPTS)
def clip(x, lo, hi):
    return minimum(maximum(x, lo), hi)


# --------------------------------------------------------------------------------- the paths
@njit(**_OPTS)
def add_point(F, r, base, px, py, pz, restart):
    """Append a point to the running sums of row r's path at columns base.. of F (a restart
    begins a new path first); a point with a missing coordinate is not appended."""
    if restart:
        for k in range(PATH_WIDTH):
            F[r, base + k] = 0.0
    if not (isfin(px) and isfin(py) and isfin(pz)):
        return
    count = F[r, base + _COUNT]
    if count == 0.0:
        F[r, base + _FIRST], F[r, base + _FIRST + 1], F[r, base + _FIRST + 2] = px, py, pz
    q0, q1, q2 = (px - F[r, base + _FIRST], py - F[r, base + _FIRST + 1],
                  pz - F[r, base + _FIRST + 2])  # fmt: skip
    l0, l1, l2 = F[r, base + _LAST], F[r, base + _LAST + 1], F[r, base + _LAST + 2]
    c = base + _CROSS
    F[r, c] = F[r, c] + (l1 * q2 - l2 * q1)
    F[r, c + 1] = F[r, c + 1] + (l2 * q0 - l0 * q2)
    F[r, c + 2] = F[r, c + 2] + (l0 * q1 - l1 * q0)
    F[r, base + _LAST], F[r, base + _LAST + 1], F[r, base + _LAST + 2] = q0, q1, q2
    F[r, base + _COUNT] = count + 1.0
    q = (q0, q1, q2)
    for a in range(3):
        F[r, base + _S1 + a] = F[r, base + _S1 + a] + q[a]
    for a in range(3):
        for b in range(3):
            qq = q[a] * q[b]
            F[r, base + _S2 + 3 * a + b] = F[r, base + _S2 + 3 * a + b] + qq
            for k in range(3):
                s = base + _S3 + 9 * a + 3 * b + k
                F[r, s] = F[r, s] + qq * q[k]


@njit(**_OPTS)
def smallest_eigenvector(m):
    """The unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix, by cyclic
    Jacobi rotations (to the last bit, whatever the gap between the eigenvalues)."""
    a = m.copy()
    v = np.eye(3)
    for _ in range(50):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        scale = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2] + 2.0 * off
        if off <= 1e-32 * scale or off == 0.0:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / math.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # A <- A J
                akp, akq = a[k, p], a[k, q]
                a[k, p] = c * akp - s * akq
                a[k, q] = s * akp + c * akq
            for k in range(3):  # A <- J^T A
                apk, aqk = a[p, k], a[q, k]
                a[p, k] = c * apk - s * aqk
                a[q, k] = s * apk + c * aqk
            for k in range(3):  # V <- V J
                vkp, vkq = v[k, p], v[k, q]
                v[k, p] = c * vkp - s * vkq
                v[k, q] = s * vkp + c * vkq
    j = 0
    if a[1, 1] < a[j, j]:
        j = 1
    if a[2, 2] < a[j, j]:
        j = 2
    return v[0, j], v[1, j], v[2, j]


@njit(**_OPTS)
def path_features(F, r, base, epsilon):
    """(known, angle in degrees, radius, linear distance, direction x, y, z) of row r's path:
    unknown below 3 points or a movement shorter than epsilon (trajectory.features)."""
    count = F[r, base + _COUNT]
    l = np.empty(3)
    for a in range(3):
        l[a] = F[r, base + _LAST + a]
    length = math.sqrt(l[0] * l[0] + l[1] * l[1] + l[2] * l[2])
    if not (count >= 3.0 and length >= epsilon):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    n = count
    safe_n = max(n, 1.0)
    mu = np.empty(3)
    s2 = np.empty((3, 3))
    s3 = np.empty((3, 9))
    cross = np.empty(3)
    for a in range(3):
        mu[a] = F[r, base + _S1 + a] / safe_n
        cross[a] = F[r, base + _CROSS + a]
        for b in range(3):
            s2[a, b] = F[r, base + _S2 + 3 * a + b]
        for k in range(9):
            s3[a, k] = F[r, base + _S3 + 9 * a + k]
    m2 = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            m2[a, b] = s2[a, b] - safe_n * mu[a] * mu[b]
    n0, n1, n2 = smallest_eigenvector(m2)
    if n2 < -1e-12 or (
        abs(n2) <= 1e-12 and (n0 < -1e-12 or (abs(n0) <= 1e-12 and n1 < 0.0))
    ):  # oriented with positive z; a vertical plane: positive x, then y
        n0, n1, n2 = -n0, -n1, -n2
    normal = np.array((n0, n1, n2))
    along = l[0] * n0 + l[1] * n1 + l[2] * n2
    u = np.empty(3)
    for a in range(3):
        u[a] = l[a] - along * normal[a]
    u_norm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    if u_norm > 0.0:
        for a in range(3):
            u[a] = u[a] / u_norm
    else:
        u[0], u[1], u[2] = 1.0, 0.0, 0.0
    axes = np.empty((2, 3))
    axes[0, :] = u
    axes[1, 0] = n1 * u[2] - n2 * u[1]
    axes[1, 1] = n2 * u[0] - n0 * u[2]
    axes[1, 2] = n0 * u[1] - n1 * u[0]
    proj = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            proj[a, b] = (1.0 if a == b else 0.0) - normal[a] * normal[b]
    p_mu = np.empty(3)
    for a in range(3):
        p_mu[a] = proj[a, 0] * mu[0] + proj[a, 1] * mu[1] + proj[a, 2] * mu[2]
    s2p = 0.0
    for a in range(3):
        for b in range(3):
            s2p += s2[a, b] * proj[a, b]
    mu_p_mu = mu[0] * p_mu[0] + mu[1] * p_mu[1] + mu[2] * p_mu[2]
    w = np.empty(3)
    for a in range(3):
        acc = 0.0
        for k in range(9):
            acc += s3[a, k] * proj[k // 3, k % 3]
        s2_p_mu = s2[a, 0] * p_mu[0] + s2[a, 1] * p_mu[1] + s2[a, 2] * p_mu[2]
        w[a] = acc - mu[a] * (s2p - 2.0 * n * mu_p_mu) - 2.0 * s2_p_mu
    rv = np.empty(2)
    for j in range(2):
        rv[j] = -(axes[j, 0] * w[0] + axes[j, 1] * w[1] + axes[j, 2] * w[2])
    tmp = np.empty((2, 3))
    for j in range(2):
        for b in range(3):
            tmp[j, b] = axes[j, 0] * m2[0, b] + axes[j, 1] * m2[1, b] + axes[j, 2] * m2[2, b]
    sc = np.empty((2, 2))
    for j in range(2):
        for k in range(2):
            sc[j, k] = tmp[j, 0] * axes[k, 0] + tmp[j, 1] * axes[k, 1] + tmp[j, 2] * axes[k, 2]
    suu, suv, svv = sc[0, 0], sc[0, 1], sc[1, 1]
    det = suu * svv - suv * suv
    trace = suu + svv
    ok = det > STRAIGHT * trace * trace
    if not ok:
        det = 1.0
    c0 = ((sc[0, 0] * rv[0] + sc[0, 1] * rv[1]) - trace * rv[0]) / (2.0 * det)
    c1 = ((sc[1, 0] * rv[0] + sc[1, 1] * rv[1]) - trace * rv[1]) / (2.0 * det)
    radius = math.sqrt(max(c0 * c0 + c1 * c1 + trace / safe_n, 0.0))
    f0 = -(axes[0, 0] * mu[0] + axes[0, 1] * mu[1] + axes[0, 2] * mu[2]) - c0
    f1 = -(axes[1, 0] * mu[0] + axes[1, 1] * mu[1] + axes[1, 2] * mu[2]) - c1
    e0 = (axes[0, 0] * l[0] + axes[0, 1] * l[1] + axes[0, 2] * l[2]) + f0
    e1 = (axes[1, 0] * l[0] + axes[1, 1] * l[1] + axes[1, 2] * l[2]) + f1
    phi = math.atan2(f0 * e1 - f1 * e0, f0 * e0 + f1 * e1) * TO_DEGREES
    centre = np.empty(3)
    for a in range(3):
        centre[a] = mu[a] + (c0 * axes[0, a] + c1 * axes[1, a])
    t0 = cross[0] + (l[1] * centre[2] - l[2] * centre[1])
    t1 = cross[1] + (l[2] * centre[0] - l[0] * centre[2])
    t2 = cross[2] + (l[0] * centre[1] - l[1] * centre[0])
    turned = t0 * n0 + t1 * n1 + t2 * n2
    estimate = turned / max(radius * radius, 1e-300) * TO_DEGREES
    turns = np.rint((estimate - phi) / 360.0)
    angle = phi + 360.0 * min(max(turns, -1.0), 1.0)
    angle = min(max(angle, -359.999999), 359.999999)
    if not ok:
        return True, 0.0, INF, length, l[0], l[1], l[2]
    return True, angle, radius, length, l[0], l[1], l[2]


@njit(**_OPTS)
def membership(dx, dy, dz, ux, uy, uz):
    """The degree 0..100 of direction (dx, dy, dz) in the direction class of unit vector
    (ux, uy, uz): 100 at 0 degrees from it, falling linearly to 0 at 45 (skfuzzy.trimf 0, 0,
    45)."""
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not norm > 0.0:
        norm = 1.0
    cos = (dx / norm) * ux + (dy / norm) * uy
    cos = cos + (dz / norm) * uz
    cos = min(max(cos, -1.0), 1.0)
    angle = math.acos(cos) * TO_DEGREES
    if angle == 0.0:
        return 100.0
    if 0.0 < angle < 45.0:
        return 100.0 * ((45.0 - angle) / 45.0)
    return 0.0
