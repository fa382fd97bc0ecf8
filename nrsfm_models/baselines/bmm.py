"""Dai, Li and He, "A Simple Prior-free Method for Non-Rigid Structure-from-Motion
Factorization" (CVPR 2012): the block matrix method (BMM), in NumPy/SciPy, deterministic.

Model (the paper's column convention; the arrays here hold points as rows, (F, P, 3)). Frame i
sees W_i = R_i S_i (2 x P), R_i the first two rows of a rotation, S_i = sum_k c_ik B_k a
combination of K basis shapes. Stacked, W (2F x P) = Pi B with Pi (2F x 3K), Pi_i = [c_i1 R_i
... c_iK R_i], so W has rank 3K. The three steps:

1. **Factorisation.** W, centred per row, = U D V^T; Pi^ = U_3K D^1/2, B^ = D^1/2 V_3K^T. The
   true Pi = Pi^ G for an unknown invertible G (3K x 3K).
2. **Corrective triple.** Only one column triple G_k (3K x 3) of G is needed: Pi^_i G_k =
   c_ik R_i has two orthogonal rows of equal length. In Q_k = G_k G_k^T these conditions are
   linear (a^T Q a = b^T Q b, a^T Q b = 0 for the rows a, b of Pi^_i), so Q_k lies in the null
   space of a 2F x 3K(3K+1)/2 matrix, which has dimension 2K^2 - K (Xiao and Kanade's
   ambiguity; Akhter et al. 2009 showed it harmless for the rotations). Dai et al.'s
   observation: the valid Q_k are the positive semidefinite rank-3 members of that space, and
   minimising the trace norm over it (normalised to exclude 0) finds one without any prior on
   the shapes. Solved here by ADMM (:func:`_trace_norm`); on real tracks the minimiser is not
   exactly rank 3, so G_k is refined by Levenberg-Marquardt on the same orthonormality
   equations at rank 3 (as Dai et al.'s code refines its SDP solution), started from each
   triple of the minimiser's leading eigenvectors, the lowest residual kept
   (:func:`corrective_triple`). R_i is the orthonormal 2 x 3 nearest to Pi^_i G_k; its sign is
   fixed frame by frame (the paper's code: consecutive cameras turn by less than 90 degrees),
   so frames must be in temporal order; the world frame is the first camera's.
3. **Shape.** Given the R_i, min ||S#||_* subject to W = R S, where S# (F x 3P) holds frame i's
   X, Y, Z rows side by side: S# has rank K while the usual 3F x P arrangement has rank 3K, so
   its nuclear norm is the convex surrogate of the K-basis model. The constraint is solved
   exactly: S_i = R_i^T W_i + r3_i z_i^T for any depths z_i (r3_i = r1_i x r2_i), so the problem
   is an unconstrained one in the depths, solved by ADMM with singular value thresholding
   (:func:`_nuclear_norm_shapes`). As in Dai et al.'s code, S# is finally truncated to rank K
   (``project_rank``; it costs a small reprojection error, reported).

Ambiguities left, as in every orthographic NRSfM: one global rotation (fixed here: the world
frame of ``S_world`` is the first camera's) and one global depth reflection of ``S`` (camera
frame); without temporal order, also one depth reflection per frame (the sign rule above).
"""
from __future__ import annotations

import itertools
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..data.sequence import DataError, Sequence
from ..errors import ConfigError

SQRT2 = np.sqrt(2.0)
# the default rank rule: the smallest K whose rank-3K truncation leaves at most this fraction of
# the centred measurements' Frobenius norm (default_rank); chosen without ground truth
RANK_RESIDUAL = 1e-3
REFINE_EIGENVECTORS = 5  # corrective_triple refines from every triple of this many leading eigenvectors


class BMMNotConverged(RuntimeWarning):
    """An iterative step of BMM stopped at its iteration limit; the result's ``converged`` is
    False and its ``diagnostics`` name the step and its residuals."""


@dataclass
class BMMResult:
    """BMM's reconstruction. ``S`` (F, P, 3): the camera frame of the input, centred per frame
    (add ``centroid`` to x, y for the input's image coordinates), input units; ``S_world``
    (F, P, 3): BMM's own world frame, S = S_world @ rotations^T per frame; ``rotations``
    (F, 3, 3); ``reprojection_error`` (F,): mean distance of the input points to R_i S_i.
    ``converged``: every iterative step met its tolerance (otherwise a BMMNotConverged warning
    was issued); ``diagnostics``: per step iterations, residuals and times."""

    S: np.ndarray
    S_world: np.ndarray
    rotations: np.ndarray
    centroid: np.ndarray
    reprojection_error: np.ndarray
    K: int
    converged: bool
    diagnostics: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# input


def _svd(X: np.ndarray, compute_uv: bool = True, full_matrices: bool = False):
    """The SVD (thin by default); LAPACK's divide-and-conquer driver (NumPy's) fails to converge on the odd
    well-conditioned matrix (seen in the shape ADMM), so those fall back to the QR driver."""
    try:
        return np.linalg.svd(X, full_matrices=full_matrices, compute_uv=compute_uv)
    except np.linalg.LinAlgError:
        from scipy.linalg import svd

        return svd(X, full_matrices=full_matrices, compute_uv=compute_uv, lapack_driver="gesvd")



def _tracks(W_or_tracks) -> np.ndarray:
    """(F, P, 2) float64 complete tracks from a Sequence or an array; errors name the argument."""
    if isinstance(W_or_tracks, Sequence):
        seq = W_or_tracks
        if not seq.mask.all():
            missing = int((~seq.mask).sum())
            raise DataError(f"bmm: W_or_tracks {seq.name!r} has {missing} missing point(s) of {seq.mask.size}; BMM "
                            "needs every point in every frame (complete tracks)")
        return seq.W.astype(np.float64)
    try:
        W = np.asarray(W_or_tracks, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"bmm: W_or_tracks must be a Sequence or a numeric (F, P, 2) array ({exc})") from None
    if W.ndim != 3 or W.shape[-1] != 2:
        hint = " (a paper-layout 2F x P matrix M is M.reshape(F, 2, P).transpose(0, 2, 1))" if W.ndim == 2 else ""
        raise ConfigError(f"bmm: W_or_tracks must have shape (F, P, 2); got {W.shape}{hint}")
    if not np.isfinite(W).all():
        bad = int((~np.isfinite(W)).sum())
        raise DataError(f"bmm: W_or_tracks has {bad} non-finite value(s); BMM needs every point in every frame "
                        "(complete tracks)")
    # BLAS rounds differently for other memory layouts, and the ADMM steps carry that into the
    # result (up to 1e-2 on a slow-camera take): one layout keeps equal tracks to one answer
    return np.ascontiguousarray(W)


def _paper_layout(W: np.ndarray) -> np.ndarray:
    """(F, P, 2) -> (2F, P), rows 2i, 2i+1 = x, y of frame i."""
    return W.transpose(0, 2, 1).reshape(-1, W.shape[1])


def max_rank(n_frames: int, n_points: int) -> int:
    """The largest K BMM can take: 3K <= rank of the centred W (<= min(2F, P - 1)), and at least
    as many orthonormality equations (2F) as the corrective step's unknowns not fixed by the
    ambiguity (3K(3K+1)/2 - (2K^2 - K) = 5K(K+1)/2)."""
    K = min(2 * n_frames, n_points - 1) // 3
    while K >= 1 and 5 * K * (K + 1) // 2 > 2 * n_frames:
        K -= 1
    return K


def _check_rank(K, F: int, P: int) -> int:
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)):
        raise ConfigError(f"bmm: K (the number of basis shapes) must be an integer; got {K!r}")
    top = max_rank(F, P)
    if not 1 <= K <= top:
        raise ConfigError(f"bmm: K must be in 1..{top} for {F} frames and {P} points (3K <= min(2F, P - 1) and "
                          f"5K(K+1)/2 <= 2F); got {K}")
    return int(K)


def default_rank(W_or_tracks, residual: float = RANK_RESIDUAL) -> int:
    """The K used when none is given, from the data alone: the smallest K whose rank-3K
    truncation of the centred measurement matrix leaves at most ``residual`` of its Frobenius
    norm (capped at :func:`max_rank`). No ground truth is involved."""
    W = _tracks(W_or_tracks)
    F, P = W.shape[:2]
    M = _paper_layout(W - W.mean(1, keepdims=True))
    sv = _svd(M, compute_uv=False)
    total = float((sv ** 2).sum())
    top = max_rank(F, P)
    if top < 1:
        raise ConfigError(f"bmm: {F} frames and {P} points are too few for BMM (even K = 1 needs 2F >= 5 and P >= 4)")
    if total == 0.0:
        return 1
    tail = np.sqrt(np.maximum(total - np.cumsum(sv ** 2), 0.0) / total)  # tail[r - 1]: residual of rank r
    for K in range(1, top + 1):
        if tail[min(3 * K, len(tail)) - 1] <= residual:
            return K
    return top


# ---------------------------------------------------------------------------------------------
# symmetric matrices as vectors: svec(A) . svec(B) = <A, B>_F


def _svec_index(d: int):
    i, j = np.triu_indices(d)
    return i, j, np.where(i == j, 1.0, SQRT2)


def _svec(M: np.ndarray, index) -> np.ndarray:
    i, j, w = index
    return M[..., i, j] * w


def _smat(x: np.ndarray, d: int, index) -> np.ndarray:
    i, j, w = index
    M = np.zeros((d, d))
    M[i, j] = x / w
    return M + np.triu(M, 1).T


# ---------------------------------------------------------------------------------------------
# step 2: the corrective triple and the rotations


def _orthonormality_rows(Pi: np.ndarray, index) -> np.ndarray:
    """(2F, n): row 2i is svec(a a^T - b b^T), row 2i+1 svec((a b^T + b a^T) / 2) for the rows a,
    b of Pi^_i, so that A svec(Q) = 0 says Pi^_i Q Pi^_i^T is a multiple of I_2 for every i."""
    a, b = Pi[0::2], Pi[1::2]
    equal = np.einsum("fi,fj->fij", a, a) - np.einsum("fi,fj->fij", b, b)
    ab = np.einsum("fi,fj->fij", a, b)
    orth = 0.5 * (ab + ab.transpose(0, 2, 1))
    A = np.empty((2 * len(a), len(index[0])))
    A[0::2], A[1::2] = _svec(equal, index), _svec(orth, index)
    return A


def _trace_norm(N: np.ndarray, c: np.ndarray, d: int, index, max_iter: int, tol: float) -> tuple:
    """min ||Q||_* over symmetric Q with svec(Q) in span(N) (orthonormal columns) and <C, Q> = 1
    (c = svec(C)), by ADMM on Q (affine set) = Z (trace-norm prox: soft-thresholded
    eigenvalues). Returns (Z, info).

    On noise-free synthetic tracks the minimiser came out PSD, but of rank 4, not 3 (lambda_4 at
    1-17 % of lambda_3), hence the refinement that follows. Real tracks are not exactly rank
    3K, the computed null space only approximates the true one, and it need not hold any PSD
    member at all (on pickup, K = 12, min tr(Q) over the PSD members stalls at a relative
    infeasibility of 1.5e-2), so, like Dai et al.'s SDP (which bounds the trace norm through
    [X Q; Q^T Y] >= 0, Q itself unconstrained), the PSD constraint is left to the rank-3
    extraction that follows."""
    c_span = N @ (N.T @ c)
    cc = float(c_span @ c_span)
    if cc <= 1e-14 * float(c @ c):
        raise ConfigError("bmm: the normalisation <Pi^T Pi, Q> = 1 is orthogonal to the orthonormality null space; "
                          "the measurements are degenerate for this K")

    def affine(y):  # Frobenius projection onto {x in span(N): c . x = 1}
        x = N @ (N.T @ y)
        return x + (1.0 - float(c_span @ y)) / cc * c_span

    def prox(y, tau):  # argmin tau ||Z||_* + |Z - Y|^2 / 2 for symmetric Y
        lam, V = np.linalg.eigh(_smat(y, d, index))
        return _svec((V * (np.sign(lam) * np.maximum(np.abs(lam) - tau, 0.0))) @ V.T, index)

    x = affine(np.zeros_like(c))
    z, u = x.copy(), np.zeros_like(c)
    rho = 1.0 / max(float(np.linalg.norm(x)), 1e-300)  # so that a threshold 1 / rho is comparable to Q's size
    n = len(c)
    for it in range(1, max_iter + 1):
        x = affine(z - u)
        z_old = z
        z = prox(x + u, 1.0 / rho)
        u += x - z
        r = float(np.linalg.norm(x - z))
        s = rho * float(np.linalg.norm(z - z_old))
        eps_pri = tol * (np.sqrt(n) * 1e-3 + max(np.linalg.norm(x), np.linalg.norm(z)))
        eps_dual = tol * (np.sqrt(n) * 1e-3 + rho * np.linalg.norm(u))
        if r <= eps_pri and s <= eps_dual:
            break
        if it % 10 == 0:  # residual balancing (Boyd et al. 2011, 3.4.1)
            if r > 10 * s:
                rho, u = rho * 2, u / 2
            elif s > 10 * r:
                rho, u = rho / 2, u * 2
    converged = r <= eps_pri and s <= eps_dual
    lam = np.linalg.eigvalsh(_smat(z, d, index))
    return z, {"iterations": it, "converged": bool(converged), "primal_residual": r / max(np.linalg.norm(z), 1e-300),
               "dual_residual": s, "trace_norm": float(np.abs(lam).sum())}


def _orthonormality_residuals(Pi: np.ndarray, G: np.ndarray) -> np.ndarray:
    """The orthonormality equations at Q = G G^T, per frame (|m1|^2 - |m2|^2, 2 m1.m2) for the
    rows m1, m2 of Pi^_i G (A svec(Q) up to a factor 2 on the second), divided by the same
    normalisation as the trace-norm step, <C, Q> = mean_i (|m1|^2 + |m2|^2): zero exactly when
    every frame's rows are orthogonal and of equal length; invariant to the scale of G.

    One scale for all frames, not one per frame: dividing each frame by its own |m1|^2 + |m2|^2
    (a frame's relative error) has many more local minima (yoga, K = 10: from the trace-norm
    start it stalled at an RMS residual 14x the minimum found this way, and the best of 12
    random starts at 6x)."""
    M = (Pi @ G).reshape(-1, 2, 3)
    n1, n2, m12 = (M[:, 0] ** 2).sum(1), (M[:, 1] ** 2).sum(1), (M[:, 0] * M[:, 1]).sum(1)
    scale = (n1 + n2).mean() + 1e-300
    return np.concatenate([n1 - n2, 2 * m12]) / scale


def _orthonormality_jacobian(Pi: np.ndarray, G: np.ndarray) -> np.ndarray:
    """(2F, 9K) derivative of _orthonormality_residuals with respect to G (row-major ravel)."""
    a, b = Pi[0::2], Pi[1::2]
    m1, m2 = a @ G, b @ G
    n1, n2, m12 = (m1 ** 2).sum(1), (m2 ** 2).sum(1), (m1 * m2).sum(1)
    scale = (n1 + n2).mean() + 1e-300
    outer = lambda u, v: np.einsum("fi,fj->fij", u, v).reshape(len(u), -1)  # noqa: E731
    dn1, dn2, dm12 = 2 * outer(a, m1), 2 * outer(b, m2), outer(a, m2) + outer(b, m1)
    dscale = (dn1 + dn2).mean(0)
    values = np.concatenate([n1 - n2, 2 * m12])
    return (np.concatenate([dn1 - dn2, 2 * dm12]) - np.outer(values / scale, dscale)) / scale


def _levenberg_marquardt(fun, jac, x: np.ndarray, max_iter: int, tol: float) -> tuple:
    """min |fun(x)|^2 by Levenberg-Marquardt (damping lam * (diag(J^T J) + 1e-12 max), so the
    scale and rotation gauge of G, where J^T J is singular, stay harmless). Converged when a
    nearly undamped (Gauss-Newton) step lowers the cost by less than ``tol`` relative, when the
    RMS residual is below 1e-14 (``fun`` is scale-free here; on noise-free tracks progress along
    the ambiguity directions, where the residual is flat to first order, stalls near 3e-15),
    or when no step lowers the cost at all; a heavily damped small step is not
    taken for convergence. In NumPy rather than SciPy's MINPACK: that one's results varied
    from call to call with identical inputs (SciPy 1.17, these residuals: the ends differed by
    up to 1e-7 in the rotations), which made bmm() unrepeatable."""
    r = fun(x)
    cost = float(r @ r)
    lam, evaluations, converged = 1e-3, 1, False
    for it in range(1, max_iter + 1):
        J = jac(x)
        H, g = J.T @ J, J.T @ r
        damping = np.diag(H) + 1e-12 * np.diag(H).max() + 1e-300
        while True:
            step = np.linalg.solve(H + lam * np.diag(damping), -g)
            x_new = x + step
            r_new = fun(x_new)
            evaluations += 1
            cost_new = float(r_new @ r_new)
            if cost_new <= cost:
                break
            lam *= 4.0
            if lam > 1e16:  # no step lowers the cost: a minimum to rounding
                return x, {"iterations": it, "evaluations": evaluations, "converged": True}
        stalled = cost - cost_new <= tol * cost and lam <= 1e-3
        x, r, cost = x_new, r_new, cost_new
        lam = max(lam / 4.0, 1e-12)
        if stalled or cost <= len(r) * 1e-28:  # scale-free residuals: 1e-14 RMS is as far as it gets
            converged = True
            break
    return x, {"iterations": it, "evaluations": evaluations, "converged": converged}


def _refine_triple(Pi: np.ndarray, G: np.ndarray, max_iter: int, tol: float) -> tuple:
    shape = G.shape
    before = float(np.sqrt(np.mean(_orthonormality_residuals(Pi, G) ** 2)))
    x, info = _levenberg_marquardt(lambda g: _orthonormality_residuals(Pi, g.reshape(shape)),
                                   lambda g: _orthonormality_jacobian(Pi, g.reshape(shape)), G.ravel(), max_iter, tol)
    G_new = x.reshape(shape)
    G_new = G_new * (np.linalg.norm(G) / np.linalg.norm(G_new))  # the residuals ignore the scale of G
    info["rms_residual_before"] = before
    info["rms_residual_after"] = float(np.sqrt(np.mean(_orthonormality_residuals(Pi, G_new) ** 2)))
    return G_new, info


def corrective_triple(Pi: np.ndarray, K: int, max_iter: int = 20000, tol: float = 1e-7, refine: bool = True,
                      refine_max_iter: int = 500, refine_tol: float = 1e-12) -> tuple:
    """G_k (3K x 3) from Pi^ (2F x 3K): Dai et al.'s trace-norm minimisation over the
    orthonormality null space (:func:`_trace_norm`), its PSD rank-3 part, then (``refine``)
    Levenberg-Marquardt on the orthonormality residuals of G (:func:`_orthonormality_residuals`).
    The normalisation that excludes Q = 0 is <C, Q> = 1 with C = Pi^T Pi / 2F (the rows of
    Pi^_i G_k have mean squared length 1): unlike the code's sum of null-space coordinates it
    does not depend on the null-space basis, and on yoga (K = 9, 10, 12) it gave the lower
    residuals and camera errors of the two."""
    d = 3 * K
    index = _svec_index(d)
    A = _orthonormality_rows(Pi, index)
    m = 2 * K * K - K  # the dimension of the null space for noise-free rank-3K data
    _, sv, Vt = _svd(A, full_matrices=True)
    sv = np.concatenate([sv, np.zeros(Vt.shape[0] - len(sv))])
    N = Vt[-m:].T  # the right singular vectors of the m smallest singular values
    info = {"null_space_dim": m, "null_space_gap": float(sv[-m - 1] / sv[0]) if len(sv) > m else float("inf"),
            "null_space_residual": float(sv[-m] / sv[0])}
    C = Pi.T @ Pi / len(Pi)
    Z, info["trace_norm"] = _trace_norm(N, _svec(C, index), d, index, max_iter, tol)
    lam, V = np.linalg.eigh(_smat(Z, d, index))
    lam, V = lam[::-1], V[:, ::-1]  # descending: the PSD rank-3 part is the top three
    if lam[2] <= 0:
        raise ConfigError(f"bmm: the trace-norm solution has fewer than 3 positive eigenvalues ({lam[:4]}); the tracks "
                          "do not fit K basis shapes under an orthographic camera")
    rest = np.abs(lam[3:])
    info["eigenvalues"] = [float(v) for v in lam[np.argsort(-np.abs(lam))][:6]]
    info["rank3_ratio"] = float(rest.max() / lam[2]) if len(rest) else 0.0  # 0 when Q is PSD of rank 3
    if refine:
        # the trace-norm solution is rarely rank 3 on real tracks (lambda_4 / lambda_3 near 1), so its
        # top three eigenvectors are only one plausible start: refine from every triple of the top
        # five and keep the lowest residual (yoga, K = 12: from the top three alone the residual
        # ends 4.5x higher and the Akhter/Dai error at 1.40 instead of 0.138)
        top = [i for i in range(min(REFINE_EIGENVECTORS, d)) if lam[i] > 0]
        fits = []
        for triple in itertools.combinations(top, 3):
            start = V[:, list(triple)] * np.sqrt(lam[list(triple)])
            fits.append(_refine_triple(Pi, start, refine_max_iter, refine_tol) + (triple,))
        # the first start within 1 % of the lowest residual: on noise-free data every start reaches
        # ~1e-16, and an argmin over rounding noise would pick a different (equally valid) triple
        # from one call to the next
        lowest = min(fit[1]["rms_residual_after"] for fit in fits)
        G, info["refine"], triple = next(fit for fit in fits if fit[1]["rms_residual_after"] <= 1.01 * lowest + 1e-15)
        info["refine"]["start"] = list(triple)
        info["refine"]["starts"] = len(fits)
        info["refine"]["unconverged_starts"] = sum(not fit[1]["converged"] for fit in fits)
    else:
        G = V[:, :3] * np.sqrt(lam[:3])
    info["rms_orthonormality_residual"] = float(np.sqrt(np.mean(_orthonormality_residuals(Pi, G) ** 2)))
    return G, info


def rotations_from_triple(Pi: np.ndarray, G: np.ndarray) -> tuple:
    """(R (F, 3, 3) rotations, c (F,) coefficients): R_i's first two rows are the orthonormal
    pair nearest Pi^_i G = c_i R_i (its polar factor), the third their cross product. c_i and
    R_i are known only up to a common sign per frame; frame i keeps whichever of R_i and
    diag(-1, -1, 1) R_i is nearer frame i - 1's rotation (the paper's code: consecutive
    cameras differ by less than 90 degrees)."""
    M = (Pi @ G).reshape(-1, 2, 3)
    U, s, Vh = np.linalg.svd(M, full_matrices=False)
    R2 = U @ Vh
    R = np.concatenate([R2, np.cross(R2[:, 0], R2[:, 1])[:, None]], axis=1)
    coef = s.mean(1)
    flip = np.array([-1.0, -1.0, 1.0])[:, None]
    for i in range(1, len(R)):
        if np.sum(R[i] * R[i - 1]) < np.sum((flip * R[i]) * R[i - 1]):  # tr(R_i^T R_{i-1}) vs the flipped one
            R[i] = flip * R[i]
            coef[i] = -coef[i]
    # the global rotation is free (G_k -> G_k O leaves every residual unchanged, and the refinement
    # ends anywhere on that orbit, differently from one call to the next at rounding level): fix
    # it so that the world frame is the first camera's, R_0 = I
    return R @ R[0].T, coef


# ---------------------------------------------------------------------------------------------
# step 3: the shapes


def _sharp(S: np.ndarray) -> np.ndarray:
    """(F, P, 3) -> S# (F, 3P): frame i's X, Y, Z coordinates side by side."""
    return S.transpose(0, 2, 1).reshape(len(S), -1)


def _unsharp(X: np.ndarray) -> np.ndarray:
    return X.reshape(len(X), 3, -1).transpose(0, 2, 1)


def _svt(X: np.ndarray, tau: float) -> np.ndarray:
    """Singular value thresholding, argmin tau ||Y||_* + |Y - X|^2 / 2. For a tall X (F >> 3P,
    e.g. drink's 1102 x 123) through the eigenvectors of the small Gram matrix X^T X, about
    1.6x faster than the SVD; its singular values are exact only above ~1e-8 of the largest,
    so a threshold below 1e-6 of it takes the SVD."""
    if X.shape[0] > 2 * X.shape[1]:
        lam, V = np.linalg.eigh(X.T @ X)
        sigma = np.sqrt(np.maximum(lam, 0.0))
        if tau >= 1e-6 * sigma[-1]:
            keep = sigma > tau
            V = V[:, keep]
            return (X @ V * (1.0 - tau / sigma[keep])) @ V.T
    U, s, Vh = _svd(X)
    s = np.maximum(s - tau, 0.0)
    r = int((s > 0).sum())
    return (U[:, :r] * s[:r]) @ Vh[:r]


def _nuclear_norm_shapes(Wc: np.ndarray, R: np.ndarray, max_iter: int, tol: float) -> tuple:
    """min ||S#||_* s.t. R_i S_i = W_i (every frame), with S_i = R_i^T W_i + r3_i z_i^T: the map
    L: depths z (F, P) -> S# is an isometry (|r3_i| = 1), so ADMM on X = A# + L(z) has closed-form
    steps: X by singular value thresholding, z = L^T(X - A# + U). Returns (S (F, P, 3), info)."""
    base = np.einsum("fpc,fcj->fpj", Wc, R[:, :2])  # (F, P, 3): the points of R_i^T W_i
    A = _sharp(base)
    r3 = R[:, 2]  # (F, 3)
    F, P = Wc.shape[:2]

    def lift(z):  # L(z): (F, P) -> (F, 3P)
        return (r3[:, :, None] * z[:, None, :]).reshape(F, -1)

    def lower(X):  # L^T(X): (F, 3P) -> (F, P)
        return np.einsum("fc,fcp->fp", r3, X.reshape(F, 3, P))

    # the convex problem needs no good start: flat depths. Over-relaxation (alpha = 1.6, Boyd et
    # al. 2011, 3.4.3) and residual balancing of rho: about 3x fewer iterations on Akhter's data
    alpha = 1.6
    z = np.zeros((F, P))
    U = np.zeros_like(A)
    rho = np.sqrt(min(A.shape)) / max(_svd(A, compute_uv=False)[0], 1e-300)
    n = A.size
    for it in range(1, max_iter + 1):
        Y = A + lift(z)
        X = _svt(Y - U, 1.0 / rho)
        X_relaxed = alpha * X + (1 - alpha) * Y
        z_old = z
        z = lower(X_relaxed - A + U)
        Y = A + lift(z)
        U += X_relaxed - Y
        r = float(np.linalg.norm(X - Y))
        dual = rho * float(np.linalg.norm(z - z_old))
        eps_pri = tol * (np.sqrt(n) * 1e-3 + max(np.linalg.norm(X), np.linalg.norm(Y)))
        eps_dual = tol * (np.sqrt(n) * 1e-3 + rho * np.linalg.norm(U))
        if r <= eps_pri and dual <= eps_dual:
            break
        if it % 10 == 0:
            if r > 10 * dual:
                rho, U = rho * 2, U / 2
            elif dual > 10 * r:
                rho, U = rho / 2, U * 2
    converged = r <= eps_pri and dual <= eps_dual
    S = _unsharp(A + lift(z))  # satisfies R_i S_i = W_i exactly
    sv = _svd(_sharp(S), compute_uv=False)
    return S, {"iterations": it, "converged": bool(converged), "primal_residual": r / max(np.linalg.norm(Y), 1e-300),
               "dual_residual": dual, "nuclear_norm": float(sv.sum()),
               "singular_values": [float(v) for v in sv[:16]]}


def _project_rank(S: np.ndarray, K: int) -> np.ndarray:
    U, s, Vh = _svd(_sharp(S))
    return _unsharp((U[:, :K] * s[:K]) @ Vh[:K])


def shapes_from_rotations(W_or_tracks, rotations: np.ndarray, K: int, *, project_rank: bool = True,
                          max_iter: int = 5000, tol: float = 1e-5) -> tuple:
    """BMM's shape step alone, for known cameras ``rotations`` (F, 3, 3; only the first two rows
    of each are used): (S_world (F, P, 3) with S_i = S_world_i @ R_i^T in the camera frame, info).
    bmm() calls it with its recovered rotations; given the true ones it measures what the shape
    step loses by itself."""
    W = _tracks(W_or_tracks)
    R = np.asarray(rotations, dtype=np.float64)
    if R.shape != (W.shape[0], 3, 3):
        raise ConfigError(f"bmm: rotations must have shape (F, 3, 3) = ({W.shape[0]}, 3, 3); got {R.shape}")
    K = _check_rank(K, *W.shape[:2])
    rows = R[:, :2]
    if not np.allclose(rows @ rows.transpose(0, 2, 1), np.eye(2), atol=1e-8):
        raise ConfigError("bmm: the first two rows of every rotation must be orthonormal")
    R = np.concatenate([rows, np.cross(rows[:, 0], rows[:, 1])[:, None]], axis=1)
    Wc = W - W.mean(1, keepdims=True)
    scale = float(np.sqrt(np.mean(Wc ** 2)))
    if scale == 0.0:
        raise DataError("bmm: W_or_tracks is a single point per frame (every frame's points coincide)")
    t = time.perf_counter()
    S_world, info = _nuclear_norm_shapes(Wc / scale, R, max_iter, tol)  # tolerances assume unit-size data
    if project_rank:
        S_world = _project_rank(S_world, K)
    info["project_rank"] = project_rank
    info["seconds"] = time.perf_counter() - t
    return S_world * scale, info


# ---------------------------------------------------------------------------------------------


def bmm(W_or_tracks, K: int = None, *, project_rank: bool = True, refine: bool = True,
        corrective_max_iter: int = 20000, corrective_tol: float = 1e-7,
        shape_max_iter: int = 5000, shape_tol: float = 1e-5) -> BMMResult:
    """Dai et al.'s block matrix method on complete orthographic tracks.

    ``W_or_tracks``: a :class:`~nrsfm_models.data.Sequence` (every point observed) or an
    (F, P, 2) array of image coordinates (frames in temporal order: the sign of each camera is
    fixed against the previous frame). ``K``: the number of basis shapes (default
    :func:`default_rank`, from the data alone). ``project_rank``: truncate S# to rank K at the
    end, as Dai et al.'s code does; ``refine``: the Levenberg-Marquardt refinement of the
    corrective triple (without it, the trace-norm solution's top three eigenvectors). The
    trace-norm and nuclear-norm ADMMs stop at relative primal and dual residuals below
    ``corrective_tol`` / ``shape_tol``, the refinement at a relative cost decrease of 1e-12; a
    step that reaches its iteration limit instead warns (BMMNotConverged) and leaves
    ``converged`` False. Deterministic: the same input gives the same output, bit for bit.
    """
    started = time.perf_counter()
    W = _tracks(W_or_tracks)
    F, P = W.shape[:2]
    if max_rank(F, P) < 1:
        raise ConfigError(f"bmm: W_or_tracks has {F} frames and {P} points, too few for BMM (K = 1 needs 2F >= 5 and "
                          "P >= 4)")
    K = default_rank(W) if K is None else _check_rank(K, F, P)
    centroid = W.mean(1)
    Wc = W - centroid[:, None]
    scale = float(np.sqrt(np.mean(Wc ** 2)))
    if scale == 0.0:
        raise DataError("bmm: W_or_tracks is a single point per frame (every frame's points coincide)")
    Wn = Wc / scale  # the ADMM tolerances are relative, but their floors assume unit-size data
    diagnostics = {"K": K, "frames": F, "points": P, "scale": scale}

    t = time.perf_counter()
    U, sv, Vt = _svd(_paper_layout(Wn))
    U = U * np.where(U[np.abs(U).argmax(0), np.arange(U.shape[1])] < 0, -1.0, 1.0)  # a sign convention: determinism
    Pi = U[:, :3 * K] * np.sqrt(sv[:3 * K])
    diagnostics["factorisation"] = {"rank_residual": float(np.sqrt((sv[3 * K:] ** 2).sum() / (sv ** 2).sum())),
                                    "seconds": time.perf_counter() - t}

    t = time.perf_counter()
    G, diagnostics["corrective"] = corrective_triple(Pi, K, corrective_max_iter, corrective_tol, refine)
    R, coef = rotations_from_triple(Pi, G)
    diagnostics["corrective"]["seconds"] = time.perf_counter() - t
    diagnostics["corrective"]["coefficient_min_over_median"] = float(np.abs(coef).min() / np.median(np.abs(coef)))

    S_world, diagnostics["shape"] = shapes_from_rotations(W, R, K, project_rank=project_rank,
                                                          max_iter=shape_max_iter, tol=shape_tol)
    S = np.einsum("fij,fpj->fpi", R, S_world)
    reprojection = np.linalg.norm(S[..., :2] - Wc, axis=-1).mean(1)
    steps = {"trace-norm corrective step": diagnostics["corrective"]["trace_norm"],
             "nuclear-norm shape step": diagnostics["shape"]}
    if refine:
        steps["corrective refinement"] = diagnostics["corrective"]["refine"]
    unconverged = [name for name, info in steps.items() if not info["converged"]]
    for name in unconverged:
        warnings.warn(f"bmm: the {name} did not converge ({steps[name]})", BMMNotConverged, stacklevel=2)
    diagnostics["seconds"] = time.perf_counter() - started
    return BMMResult(S=S, S_world=S_world, rotations=R, centroid=centroid, reprojection_error=reprojection, K=K,
                     converged=not unconverged, diagnostics=diagnostics)
