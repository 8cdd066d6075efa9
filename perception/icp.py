"""Point-to-plane ICP (numba): Cauchy-weighted Levenberg-Marquardt on SE(3), hand-written 6x6 solve.

Each iteration re-associates every source point with its nearest target point (GridIndex, exact
within `max_dist_m`) and linearises E = sum rho((R p + t - q) . n) about the source centroid,
with the rotation columns scaled by the source's RMS radius so that the 6x6 normal matrix is
dimensionless. A step is kept only if the robust cost of the same point pairs does not rise;
otherwise the damping grows (the cost of the pairs never ends above the guess). Comparing the same
pairs matters: a cost that also counted unmatched points would reward poses that merely pull
more of a partly new frame onto the known map (measured: a 0.2 deg yaw bias per frame).
Points without a match are left out.

Coarse to fine: far from the answer every search is long and every pair provisional, so the
first steps use every `coarse_every`-th source point until a step is below `coarse_step_*`;
then all points, and the stop rule only applies to them. A step below the step tolerance ends
the run on the pairs it was computed from (re-associating after so small a move would only
confirm the stop). On the benchmark this halves the time (5 instead of 4 iterations, but only
one of them over all 3000 points) at the same error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from perception.nn_index import GridIndex, nearest


@dataclass(frozen=True)
class IcpParams:
    max_dist_m: float = 0.05        # association radius
    max_tangent_m: float = 0.01     # a match must lie (nearly) under the point, along the normal
    kernel_m: float = 0.01          # Cauchy scale
    max_iterations: int = 30
    step_tol_m: float = 1e-5        # stop when the accepted step is below both tolerances ...
    step_tol_rad: float = 1e-5
    cost_rtol: float = 1e-7         # ... or the relative cost decrease is below this
    stall_rtol: float = 1e-3        # ... or 3 re-associations in a row gain less than this
    damping: float = 1e-4           # initial Levenberg-Marquardt lambda (times diag)
    min_points: int = 30
    min_fitness: float = 0.3        # matched fraction of the source needed to call it converged
    min_degeneracy: float = 1e-3    # below this the result is flagged degenerate (not failed)
    # steps along eigen-directions this weak are dropped; only without a prior (a prior holds
    # those directions itself, and about its own centre, which the cut would undo)
    weak_ratio: float = 1e-3
    coarse_every: int = 4           # the first steps use every k-th source point (1: all) ...
    coarse_min_points: int = 200    # ... if that leaves this many, until a step is below:
    coarse_step_m: float = 1e-4
    coarse_step_rad: float = 1e-4
    prior_sigma_m: float = 0.0      # > 0: the guess is a prior with these standard deviations
    prior_sigma_rad: float = 0.0
    residual_sigma_m: float = 0.001  # ... weighed against point residuals of this deviation
    # > 0: rotations about the world's horizontal axes (tilt) get this prior instead: roll and
    # pitch of the guess come from the IMU's gravity reference, not from dead reckoning
    prior_tilt_sigma_rad: float = 0.0


@dataclass
class IcpResult:
    transform: np.ndarray           # 4x4, maps source into the target frame
    rmse: float                     # unweighted point-to-plane residual RMS of matched points, m
    iterations: int
    converged: bool
    degeneracy: float               # smallest / largest eigenvalue of the scaled normal matrix
    fitness: float                  # matched fraction of the (finite) source points
    cost: float                     # final robust cost per matched point
    initial_cost: float
    reason: str = ""
    # the final (Cauchy-weighted) normal matrix of the points, without the prior, in the
    # solver's coordinates: rotations about the source centroid (world axes) times lever_m,
    # then translations (world); in units of one point residual (divide by sigma^2 for 1/m^2)
    information: np.ndarray | None = None
    lever_m: float = float("nan")
    # the guess's prior in the same coordinates and units (zero without a prior), and where its
    # centre (the guessed body) lies from the source centroid, m
    prior_information: np.ndarray | None = None
    prior_offset_m: np.ndarray | None = None

    def body_jacobian(self) -> np.ndarray:
        """J mapping the solver's coordinates to the prior centre's (rotation times lever, the
        centre's translation)."""
        d = np.zeros(3) if self.prior_offset_m is None else self.prior_offset_m
        return lever_jacobian(np.ascontiguousarray(d, dtype=np.float64), float(self.lever_m))

    @property
    def degenerate(self) -> bool:
        return self.reason == "degenerate"


# -- small dense linear algebra (numba's np.linalg needs scipy, which is not a runtime dep) -----
@nb.njit(cache=True)
def solve_spd6(A, b):
    """Solve A x = b for a symmetric positive definite 6x6 A by Cholesky; NaNs if not SPD."""
    L = np.zeros((6, 6))
    x = np.empty(6)
    for i in range(6):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    x[:] = np.nan
                    return x
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.empty(6)
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@nb.njit(cache=True)
def eigh_sym(A_in, sweeps=30):
    """Eigenvalues (ascending) and eigenvectors (columns) of a small symmetric matrix by cyclic
    Jacobi rotations."""
    A = A_in.copy()
    n = A.shape[0]
    V = np.eye(n)
    for _ in range(sweeps):
        off = 0.0
        scale = 0.0
        for p in range(n):
            scale += A[p, p] * A[p, p]
            for q in range(p + 1, n):
                off += A[p, q] * A[p, q]
        if off <= 1e-28 * scale or off < 1e-300:
            break
        for p in range(n):
            for q in range(p + 1, n):
                if abs(A[p, q]) < 1e-300:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * A[p, q])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(n):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    ev = np.empty(n)
    for i in range(n):
        ev[i] = A[i, i]
    order = np.argsort(ev)
    W = np.empty((n, n))
    for j in range(n):
        for i in range(n):
            W[i, j] = V[i, order[j]]
    return ev[order], W


@nb.njit(cache=True)
def project_out_weak(xi, A, weak_ratio):
    """Drop the parts of a step along directions the data barely constrains (eigenvalue below
    weak_ratio times the largest): there the answer is the initial guess, not noise."""
    ev, V = eigh_sym(A)
    if ev[-1] <= 0.0:
        return np.zeros(6)
    out = xi.copy()
    for j in range(6):
        if ev[j] < weak_ratio * ev[-1]:
            d = 0.0
            for i in range(6):
                d += V[i, j] * xi[i]
            for i in range(6):
                out[i] -= d * V[i, j]
    return out


@nb.njit(cache=True)
def se3_step(xi, centre, lever_m):
    """4x4 increment: rotate by xi[:3]/lever about `centre`, then translate by xi[3:]."""
    wx, wy, wz = xi[0] / lever_m, xi[1] / lever_m, xi[2] / lever_m
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    R = np.eye(3)
    if th > 1e-12:
        kx, ky, kz = wx / th, wy / th, wz / th
        c, s = math.cos(th), math.sin(th)
        v = 1.0 - c
        R[0, 0] = c + kx * kx * v
        R[0, 1] = kx * ky * v - kz * s
        R[0, 2] = kx * kz * v + ky * s
        R[1, 0] = ky * kx * v + kz * s
        R[1, 1] = c + ky * ky * v
        R[1, 2] = ky * kz * v - kx * s
        R[2, 0] = kz * kx * v - ky * s
        R[2, 1] = kz * ky * v + kx * s
        R[2, 2] = c + kz * kz * v
    T = np.eye(4)
    T[:3, :3] = R
    for i in range(3):
        T[i, 3] = centre[i] + xi[3 + i] - (R[i, 0] * centre[0] + R[i, 1] * centre[1] + R[i, 2] * centre[2])
    return T


@nb.njit(cache=True)
def matmul4(A, B):
    # np.dot in numba needs scipy's BLAS, which is not a runtime dependency
    C = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += A[i, k] * B[k, j]
            C[i, j] = s
    return C


@nb.njit(cache=True)
def linearize(src, T, tgt, nrm, start, lo, cell, nx, ny, nz, max_dist, max_tangent2, kernel,
              centre, lever, A, b, match):
    """Robust cost, matched count and residual sum of squares at pose T; fills A (6x6), b (6).

    `match` holds each source point's previous match (sorted target index; -1 for none; -j-2
    for a rejected match j, kept as a search hint) and receives the new one.
    """
    A[:, :] = 0.0
    b[:] = 0.0
    k2 = kernel * kernel
    cost = 0.0
    matched = 0
    rss = 0.0
    J = np.empty(6)
    for i in range(src.shape[0]):
        x, y, z = src[i, 0], src[i, 1], src[i, 2]
        px = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        py = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        pz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        m = match[i]
        hint = m if m >= 0 else (-m - 2 if m < -1 else -1)
        j, d2 = nearest(px, py, pz, tgt, start, lo, cell, nx, ny, nz, max_dist, hint)
        match[i] = j
        if j < 0:
            continue
        n0, n1, n2 = nrm[j, 0], nrm[j, 1], nrm[j, 2]
        r = (px - tgt[j, 0]) * n0 + (py - tgt[j, 1]) * n1 + (pz - tgt[j, 2]) * n2
        if d2 - r * r > max_tangent2:
            # the nearest target point is off to the side, not below: the surface under this
            # point is missing from the target (a hole, an occlusion edge), so no match
            match[i] = -j - 2          # no pair, but keep j as the next search hint
            continue
        u = r * r / k2
        w = 1.0 / (1.0 + u)
        cost += 0.5 * k2 * math.log(1.0 + u)
        matched += 1
        rss += r * r
        ax, ay, az = px - centre[0], py - centre[1], pz - centre[2]
        J[0] = (ay * n2 - az * n1) / lever
        J[1] = (az * n0 - ax * n2) / lever
        J[2] = (ax * n1 - ay * n0) / lever
        J[3], J[4], J[5] = n0, n1, n2
        for p in range(6):
            wj = w * J[p]
            b[p] += wj * r
            for q in range(p, 6):
                A[p, q] += wj * J[q]
    for p in range(6):
        for q in range(p):
            A[p, q] = A[q, p]
    return cost, matched, rss


@nb.njit(cache=True)
def pair_stats(src, T, tgt, nrm, match, kernel):
    """Robust cost, pair count and residual sum of squares of the given point pairs
    (match[i] >= 0) at pose T, without re-association."""
    k2 = kernel * kernel
    cost = 0.0
    matched = 0
    rss = 0.0
    for i in range(src.shape[0]):
        j = match[i]
        if j < 0:
            continue
        x, y, z = src[i, 0], src[i, 1], src[i, 2]
        r = ((T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3] - tgt[j, 0]) * nrm[j, 0]
             + (T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3] - tgt[j, 1]) * nrm[j, 1]
             + (T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3] - tgt[j, 2]) * nrm[j, 2])
        cost += 0.5 * k2 * math.log(1.0 + r * r / k2)
        matched += 1
        rss += r * r
    return cost, matched, rss


@nb.njit(cache=True)
def pair_cost(src, T, tgt, nrm, match, kernel):
    """Robust cost of the given point pairs (match[i] >= 0) at pose T, without re-association."""
    return pair_stats(src, T, tgt, nrm, match, kernel)[0]


@nb.njit(cache=True)
def _prior(L, x):
    s = 0.0
    for p in range(6):
        for q in range(6):
            s += 0.5 * x[p] * L[p, q] * x[q]
    return s


@nb.njit(cache=True)
def lever_jacobian(d, lever):
    """J = [[I, 0], [-[d]x / lever, I]]: the solver's coordinates (rotation about the source
    centroid times lever, the centroid's translation) to those of the point d from the centroid
    (the same rotation, that point's translation): rotating by w about the centroid moves it by
    t + w x d."""
    J = np.eye(6)
    J[3, 1], J[3, 2] = d[2] / lever, -d[1] / lever
    J[4, 0], J[4, 2] = -d[2] / lever, d[0] / lever
    J[5, 0], J[5, 1] = d[1] / lever, -d[0] / lever
    return J


@nb.njit(cache=True)
def prior_matrix(info, d, lever):
    """The guess's prior as information on the solver's coordinates, from `info`: independent
    information on the rotation (times lever) and on the translation of the point d (from the
    centroid) whose pose was guessed: L = J^T diag(info) J with J = lever_jacobian(d, lever).
    d = 0: the prior is on the centroid itself."""
    J = lever_jacobian(d, lever)
    L = np.zeros((6, 6))
    for p in range(6):
        for q in range(6):
            s = 0.0
            for k in range(6):
                s += J[k, p] * info[k] * J[k, q]
            L[p, q] = s
    return L


@nb.njit(cache=True)
def _icp(src, init, tgt, nrm, start, lo, cell, nx, ny, nz, max_dist, max_tangent2, kernel,
         max_iter, step_tol_m, step_tol_rad, cost_rtol, lam0, weak_ratio, stall_rtol, coarse_every,
         coarse_min_points, coarse_step_m, coarse_step_rad, prior_t_info, prior_r_info,
         prior_tilt_info, prior_centre):
    n = src.shape[0]
    centre = np.zeros(3)
    for i in range(n):
        for a in range(3):
            centre[a] += init[a, 0] * src[i, 0] + init[a, 1] * src[i, 1] + init[a, 2] * src[i, 2] + init[a, 3]
    centre /= n
    lever = 0.0
    for i in range(n):
        for a in range(3):
            d = init[a, 0] * src[i, 0] + init[a, 1] * src[i, 1] + init[a, 2] * src[i, 2] + init[a, 3] - centre[a]
            lever += d * d
    lever = max(math.sqrt(lever / n), 1e-3)

    A = np.zeros((6, 6))
    b = np.zeros(6)
    T = init.copy()
    match = np.full(n, -1, np.int64)
    # coarse to fine: far from the answer every point's search is long and its pair is
    # provisional, so the first steps use every k-th point; the stop rule applies to all points
    coarse = coarse_every > 1 and n // coarse_every >= coarse_min_points
    cur = src[::coarse_every].copy() if coarse else src
    match_cur = np.full(cur.shape[0], -1, np.int64) if coarse else match
    cost, matched, rss = linearize(cur, T, tgt, nrm, start, lo, cell, nx, ny, nz, max_dist,
                                   max_tangent2, kernel, centre, lever, A, b, match_cur)
    cost0 = cost / max(matched, 1)
    # the guess as a prior: information on the rotation (times lever) and on the translation of
    # the guessed point (prior_centre; NaN: the centroid), in units of one point's residual,
    # mapped onto the solver's coordinates; scaled with the share of points in use
    xt = np.zeros(6)                   # correction so far, scaled coordinates
    info = np.empty(6)
    for p in range(3):
        info[p] = (prior_r_info if p == 2 else prior_tilt_info) / (lever * lever)
        info[p + 3] = prior_t_info
    d = np.zeros(3)
    if np.isfinite(prior_centre).all():
        for a in range(3):
            d[a] = prior_centre[a] - centre[a]
    L_full = prior_matrix(info, d, lever)
    has_prior = prior_t_info > 0.0 or prior_r_info > 0.0 or prior_tilt_info > 0.0
    frac = cur.shape[0] / n
    lp = L_full * frac
    best = cost0
    stall = 0
    lam = lam0
    converged = False
    it = 0
    M = np.empty((6, 6))
    rhs = np.empty(6)
    while it < max_iter:
        if coarse and (matched < 6 or lam > 1e6 or stall >= 3):
            # the subsample is done (or too thin): continue with every point from here
            coarse = False
            for i in range(match_cur.shape[0]):
                match[i * coarse_every] = match_cur[i]
            cur = src
            match_cur = match
            cost, matched, rss = linearize(cur, T, tgt, nrm, start, lo, cell, nx, ny, nz,
                                           max_dist, max_tangent2, kernel, centre, lever, A, b,
                                           match_cur)
            lp = L_full.copy()
            frac = 1.0
            best = (cost + _prior(lp, xt)) / max(matched, 1)
            stall = 0
            lam = max(lam0, min(lam, 1.0))
        it += 1
        if matched < 6:
            break
        dmax = 0.0
        for p in range(6):
            dmax = max(dmax, A[p, p])
        for p in range(6):
            rhs[p] = -b[p]
            for q in range(6):
                M[p, q] = A[p, q] + lp[p, q]
                rhs[p] -= lp[p, q] * xt[q]
            # Marquardt scaling with a floor, so unconstrained axes are damped too
            M[p, p] += lam * max(A[p, p], 1e-6 * dmax) + 1e-12 * dmax + 1e-300
        xi = solve_spd6(M, rhs)
        if not np.isfinite(xi).all():
            break
        if weak_ratio > 0.0 and not has_prior:
            xi = project_out_weak(xi, A, weak_ratio)
        Tn = matmul4(se3_step(xi, centre, lever), T)
        cost_n = pair_cost(cur, Tn, tgt, nrm, match_cur, kernel)
        e_old = cost + _prior(lp, xt)
        for p in range(6):
            xi[p] += xt[p]                 # xi is now the total correction if accepted
        e_new = cost_n + _prior(lp, xi)
        for p in range(6):
            xi[p] -= xt[p]
        if e_new <= e_old:
            drop = (e_old - e_new) / max(e_old, 1e-300)
            T = Tn
            for p in range(6):
                xt[p] += xi[p]
            step_t = math.sqrt(xi[3] ** 2 + xi[4] ** 2 + xi[5] ** 2)
            step_r = math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2) / lever
            if coarse and ((step_t < coarse_step_m and step_r < coarse_step_rad) or drop < cost_rtol):
                stall = 3                  # hand over to all points at the top of the loop
                continue
            if not coarse and ((step_t < step_tol_m and step_r < step_tol_rad) or drop < cost_rtol):
                # a step this small cannot change the pairs (they move by the step): finish on
                # them rather than pay for a re-association that would only confirm the stop
                cost, matched, rss = pair_stats(cur, T, tgt, nrm, match_cur, kernel)
                converged = True
                break
            # re-associate at the accepted pose; the next comparison uses these new pairs
            cost, matched, rss = linearize(cur, T, tgt, nrm, start, lo, cell, nx, ny, nz,
                                           max_dist, max_tangent2, kernel, centre, lever, A, b,
                                           match_cur)
            lam = max(lam / 3.0, 1e-7)
            # re-association can trade pairs back and forth; stop once three accepted steps in a
            # row fail to improve the best per-pair cost (so no limit cycle runs to the cap)
            per_pair = (cost + _prior(lp, xt)) / max(matched, 1)
            if per_pair < best * (1.0 - stall_rtol):
                best = per_pair
                stall = 0
            else:
                stall += 1
                if stall >= 3 and not coarse:
                    converged = True
                    break
        else:
            lam *= 6.0
            if lam > 1e6 and not coarse:
                # no descent direction left at any damping: a (local) minimum
                converged = True
                break
    # degeneracy of the final normal matrix (already dimensionless through the lever scaling)
    ev, _ = eigh_sym(A)
    degeneracy = ev[0] / ev[5] if ev[5] > 0 else 0.0
    return (T, cost / max(matched, 1), cost0, matched, cur.shape[0], rss, it, converged,
            degeneracy, A.copy(), lever, L_full, d)


@nb.njit(cache=True)
def _finite_rows(P):
    """P itself if every row is finite, else a C-contiguous copy of its finite rows."""
    n = P.shape[0]
    m = 0
    for i in range(n):
        if np.isfinite(P[i, 0]) and np.isfinite(P[i, 1]) and np.isfinite(P[i, 2]):
            m += 1
    if m == n:
        return P
    out = np.empty((m, 3))
    k = 0
    for i in range(n):
        if np.isfinite(P[i, 0]) and np.isfinite(P[i, 1]) and np.isfinite(P[i, 2]):
            out[k] = P[i]
            k += 1
    return out


class TargetCloud:
    """A target cloud with normals and its nearest-neighbour index, reusable across ICP calls."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, cell_m: float = 0.01):
        self.index = GridIndex(points, cell_m, normals=normals)

    def __len__(self) -> int:
        return len(self.index)


def _prior_info(p: IcpParams) -> tuple[float, float, float]:
    """Information of the guess per scaled coordinate, relative to one point's residual."""
    if p.prior_sigma_m <= 0 or p.prior_sigma_rad <= 0:
        return 0.0, 0.0, 0.0
    tilt = p.prior_tilt_sigma_rad if p.prior_tilt_sigma_rad > 0 else p.prior_sigma_rad
    return ((p.residual_sigma_m / p.prior_sigma_m) ** 2, (p.residual_sigma_m / p.prior_sigma_rad) ** 2,
            (p.residual_sigma_m / tilt) ** 2)


def _failed(init, reason, fitness=0.0) -> IcpResult:
    return IcpResult(np.array(init, dtype=np.float64), float("nan"), 0, False, 0.0, fitness,
                     float("nan"), float("nan"), reason)


def icp_point_to_plane(source: np.ndarray, target: np.ndarray | TargetCloud | None = None,
                       target_normals: np.ndarray | None = None, init: np.ndarray = np.eye(4),
                       params: IcpParams = IcpParams(), index_cell_m: float = 0.01,
                       prior_centre: np.ndarray | None = None) -> IcpResult:
    """Align `source` (N, 3) to `target` (M, 3) with unit `target_normals` (M, 3).

    Pass a TargetCloud as `target` (and no normals) to reuse its index. Non-finite points are
    dropped. The result never raises on bad data: it reports converged=False with a reason.
    prior_centre: the point (target frame, at the guess) whose pose the guess is, e.g. the
    body; the prior holds its translation (default: the source centroid's). A body whose tilt
    the data corrects then keeps its guessed position, not the centroid's.
    """
    init = np.ascontiguousarray(np.asarray(init, dtype=np.float64))
    if init.shape != (4, 4) or not np.isfinite(init).all():
        return _failed(np.eye(4), "bad initial guess")
    if isinstance(target, TargetCloud):
        tc = target
    else:
        if target is None or target_normals is None:
            raise ValueError("icp_point_to_plane: give target and target_normals, or a TargetCloud")
        tc = TargetCloud(target, target_normals, index_cell_m)
    idx = tc.index
    src = _finite_rows(np.ascontiguousarray(np.asarray(source, dtype=np.float64).reshape(-1, 3)))
    if src.shape[0] < params.min_points:
        return _failed(init, f"too few source points ({src.shape[0]})")
    if len(idx) < params.min_points:
        return _failed(init, f"too few target points ({len(idx)})")
    # one specialisation of the kernel: a slice such as T[:3, 3] is not contiguous, and would
    # compile a second one mid-run
    centre = np.full(3, np.nan) if prior_centre is None else \
        np.ascontiguousarray(prior_centre, np.float64).reshape(3)
    T, cost, cost0, matched, n_used, rss, it, conv, degen, info, lever, prior_info, offset = _icp(
        src, init, idx.points, idx.normals, idx.start, idx.lo, idx.cell_m, *idx.dims,
        params.max_dist_m, params.max_tangent_m ** 2, params.kernel_m, params.max_iterations,
        params.step_tol_m, params.step_tol_rad, params.cost_rtol, params.damping, params.weak_ratio,
        params.stall_rtol, params.coarse_every, params.coarse_min_points, params.coarse_step_m,
        params.coarse_step_rad, *_prior_info(params), centre)
    fitness = matched / n_used
    reason = ""
    if not conv:
        reason = "iteration cap" if it >= params.max_iterations else "no solution"
    elif fitness < params.min_fitness:
        conv, reason = False, f"low overlap (fitness {fitness:.2f})"
    elif degen < params.min_degeneracy:
        reason = "degenerate"
    return IcpResult(T, math.sqrt(rss / matched) if matched else float("nan"), int(it), bool(conv),
                     float(degen), float(fitness), cost, cost0, reason, info, float(lever),
                     prior_info, offset)


@nb.njit(cache=True)
def _transform(T, P):
    out = np.empty((P.shape[0], 3))
    for i in range(P.shape[0]):
        x, y, z = P[i, 0], P[i, 1], P[i, 2]
        for a in range(3):
            out[i, a] = T[a, 0] * x + T[a, 1] * y + T[a, 2] * z + T[a, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by the 4x4 pose T, float64 C-contiguous."""
    return _transform(np.ascontiguousarray(T, dtype=np.float64),
                      np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3)))


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error rad) of T_est against T_true."""
    D = np.linalg.inv(T_true) @ T_est
    c = np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(np.arccos(c))


def warmup() -> None:
    """Compile every ICP kernel on a tiny input (numba cache makes this fast after the first run)."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.1, 0.1, (200, 2))
    tgt = np.column_stack([xy, 0.02 * np.sin(20 * xy[:, 0]) * np.cos(15 * xy[:, 1])])
    nrm = np.tile([0.0, 0.0, 1.0], (200, 1))
    init = np.eye(4)
    init[0, 3] = 0.002
    icp_point_to_plane(tgt[:100], tgt, nrm, init, IcpParams(max_iterations=2))
    transform_points(init, tgt)
    solve_spd6(np.eye(6), np.ones(6))
    lever_jacobian(np.zeros(3), 1.0)            # called from Python by IcpResult.body_jacobian
