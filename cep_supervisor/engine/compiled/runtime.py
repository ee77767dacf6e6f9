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


# a path's fit works in rows of a scratch matrix the tick allocates once (a tick fits a path
# for each of thousands of rows: an array allocated per fit cost more than the fit itself);
# its 3x3 and 2x3 matrices are rows in row-major order
PATH_SCRATCH = (16, 27)


@njit(**_OPTS)
def smallest_eigenvector(m, a, v):
    """The unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix `m`, by cyclic
    Jacobi rotations (to the last bit, whatever the gap between the eigenvalues); `a` and `v`
    are scratch (9 each)."""
    for k in range(9):
        a[k] = m[k]
        v[k] = 1.0 if k % 4 == 0 else 0.0
    for _ in range(50):
        off = a[1] * a[1] + a[2] * a[2] + a[5] * a[5]
        scale = a[0] * a[0] + a[4] * a[4] + a[8] * a[8] + 2.0 * off
        if off <= 1e-32 * scale or off == 0.0:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[3 * p + q]
            if apq == 0.0:
                continue
            theta = (a[4 * q] - a[4 * p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / math.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # A <- A J
                akp, akq = a[3 * k + p], a[3 * k + q]
                a[3 * k + p] = c * akp - s * akq
                a[3 * k + q] = s * akp + c * akq
            for k in range(3):  # A <- J^T A
                apk, aqk = a[3 * p + k], a[3 * q + k]
                a[3 * p + k] = c * apk - s * aqk
                a[3 * q + k] = s * apk + c * aqk
            for k in range(3):  # V <- V J
                vkp, vkq = v[3 * k + p], v[3 * k + q]
                v[3 * k + p] = c * vkp - s * vkq
                v[3 * k + q] = s * vkp + c * vkq
    j = 0
    if a[4] < a[4 * j]:
        j = 1
    if a[8] < a[4 * j]:
        j = 2
    return v[j], v[3 + j], v[6 + j]


@njit(**_OPTS)
def path_features(F, r, base, epsilon, work):
    """(known, angle in degrees, radius, linear distance, direction x, y, z) of row r's path:
    unknown below 3 points or a movement shorter than epsilon (trajectory.features). `work`
    is scratch of PATH_SCRATCH."""
    count = F[r, base + _COUNT]
    l = work[0]
    for a in range(3):
        l[a] = F[r, base + _LAST + a]
    length = math.sqrt(l[0] * l[0] + l[1] * l[1] + l[2] * l[2])
    if not (count >= 3.0 and length >= epsilon):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    n = count
    safe_n = max(n, 1.0)
    mu, s2, s3, cross = work[1], work[2], work[3], work[4]  # s2 3x3, s3 3x9
    for a in range(3):
        mu[a] = F[r, base + _S1 + a] / safe_n
        cross[a] = F[r, base + _CROSS + a]
        for b in range(3):
            s2[3 * a + b] = F[r, base + _S2 + 3 * a + b]
        for k in range(9):
            s3[9 * a + k] = F[r, base + _S3 + 9 * a + k]
    m2 = work[5]  # 3x3
    for a in range(3):
        for b in range(3):
            m2[3 * a + b] = s2[3 * a + b] - safe_n * mu[a] * mu[b]
    n0, n1, n2 = smallest_eigenvector(m2, work[6], work[7])
    if n2 < -1e-12 or (
        abs(n2) <= 1e-12 and (n0 < -1e-12 or (abs(n0) <= 1e-12 and n1 < 0.0))
    ):  # oriented with positive z; a vertical plane: positive x, then y
        n0, n1, n2 = -n0, -n1, -n2
    normal = (n0, n1, n2)
    along = l[0] * n0 + l[1] * n1 + l[2] * n2
    u = work[8]
    for a in range(3):
        u[a] = l[a] - along * normal[a]
    u_norm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    if u_norm > 0.0:
        for a in range(3):
            u[a] = u[a] / u_norm
    else:
        u[0], u[1], u[2] = 1.0, 0.0, 0.0
    axes = work[9]  # 2x3: u, then normal x u
    axes[0], axes[1], axes[2] = u[0], u[1], u[2]
    axes[3] = n1 * u[2] - n2 * u[1]
    axes[4] = n2 * u[0] - n0 * u[2]
    axes[5] = n0 * u[1] - n1 * u[0]
    proj = work[10]  # 3x3
    for a in range(3):
        for b in range(3):
            proj[3 * a + b] = (1.0 if a == b else 0.0) - normal[a] * normal[b]
    p_mu = work[11]
    for a in range(3):
        p_mu[a] = proj[3 * a] * mu[0] + proj[3 * a + 1] * mu[1] + proj[3 * a + 2] * mu[2]
    s2p = 0.0
    for a in range(3):
        for b in range(3):
            s2p += s2[3 * a + b] * proj[3 * a + b]
    mu_p_mu = mu[0] * p_mu[0] + mu[1] * p_mu[1] + mu[2] * p_mu[2]
    w = work[12]
    for a in range(3):
        acc = 0.0
        for k in range(9):
            acc += s3[9 * a + k] * proj[k]
        s2_p_mu = s2[3 * a] * p_mu[0] + s2[3 * a + 1] * p_mu[1] + s2[3 * a + 2] * p_mu[2]
        w[a] = acc - mu[a] * (s2p - 2.0 * n * mu_p_mu) - 2.0 * s2_p_mu
    rv = work[13]
    for j in range(2):
        rv[j] = -(axes[3 * j] * w[0] + axes[3 * j + 1] * w[1] + axes[3 * j + 2] * w[2])
    tmp = work[14]  # 2x3
    for j in range(2):
        for b in range(3):
            tmp[3 * j + b] = (axes[3 * j] * m2[b] + axes[3 * j + 1] * m2[3 + b]
                              + axes[3 * j + 2] * m2[6 + b])  # fmt: skip
    sc = work[15]  # 2x2
    for j in range(2):
        for k in range(2):
            sc[2 * j + k] = (tmp[3 * j] * axes[3 * k] + tmp[3 * j + 1] * axes[3 * k + 1]
                             + tmp[3 * j + 2] * axes[3 * k + 2])  # fmt: skip
    suu, suv, svv = sc[0], sc[1], sc[3]
    det = suu * svv - suv * suv
    trace = suu + svv
    ok = det > STRAIGHT * trace * trace
    if not ok:
        det = 1.0
    c0 = ((sc[0] * rv[0] + sc[1] * rv[1]) - trace * rv[0]) / (2.0 * det)
    c1 = ((sc[2] * rv[0] + sc[3] * rv[1]) - trace * rv[1]) / (2.0 * det)
    radius = math.sqrt(max(c0 * c0 + c1 * c1 + trace / safe_n, 0.0))
    f0 = -(axes[0] * mu[0] + axes[1] * mu[1] + axes[2] * mu[2]) - c0
    f1 = -(axes[3] * mu[0] + axes[4] * mu[1] + axes[5] * mu[2]) - c1
    e0 = (axes[0] * l[0] + axes[1] * l[1] + axes[2] * l[2]) + f0
    e1 = (axes[3] * l[0] + axes[4] * l[1] + axes[5] * l[2]) + f1
    phi = math.atan2(f0 * e1 - f1 * e0, f0 * e0 + f1 * e1) * TO_DEGREES
    centre0 = mu[0] + (c0 * axes[0] + c1 * axes[3])
    centre1 = mu[1] + (c0 * axes[1] + c1 * axes[4])
    centre2 = mu[2] + (c0 * axes[2] + c1 * axes[5])
    t0 = cross[0] + (l[1] * centre2 - l[2] * centre1)
    t1 = cross[1] + (l[2] * centre0 - l[0] * centre2)
    t2 = cross[2] + (l[0] * centre1 - l[1] * centre0)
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
