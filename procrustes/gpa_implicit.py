"""The ``implicit`` backward of GPA: the exact derivative of the converged fixed point.

Implicit function theorem on the stationarity conditions g_i = sum_p w_ip a_ip x m_p = 0 with
the output gauge (frame 1 never rotated, omega_1 = 0). The vector-Jacobian product solves one
(3F - 3) x (3F - 3) symmetric system per sequence and never forms the (3PF) x (3PF) Jacobian.
The frames couple only through the mean, so the system is 3x3 block diagonal minus a Gram
product of rank <= 3P. ``iterative_solve`` (the default) runs conjugate gradients preconditioned
by the 3x3 diagonal blocks, O(F P) per step, in a number of steps that does not grow with F;
``structured_solve`` solves it by Woodbury in O(F P^2 + P^3); ``_dense_solve`` (Cholesky of the
assembled system, O(F^2 P + F^3)) is the tested reference and the fallback for items the other
two cannot vouch for. Derivation: docs/gpa.md, section "implicit".

This torch code is the reference. Where the compiled extension serves the device, the backward
runs the op ``gpa_implicit_backward`` instead (procrustes/ops/gpa_implicit.py, over
csrc/core/gpa_implicit.h: the same solves and rules, in double, one call for the whole VJP),
and this code redoes only the sequences the op leaves unsolved. The op has a 2-D instance too
(csrc/core/gpa_implicit2d.h), whose unsolved sequences procrustes/gpa_implicit_nd.py redoes.

Zero weights are masks: a masked point's aligned output enters the system through its weight
only (so not at all), and its own cotangent as usual, except that a zero one adds nothing (not
0 * NaN) where the aligned point is NaN.
"""
from __future__ import annotations

import torch

from . import _library
from ._double_backward import refuse_double_backward
from .reference import _safe_reciprocal, hat, masked, vee, zero_weight_masks
from .reference_gpa import exact_unit

# Relative shift of the linear solve: negligible for a well-posed fixed point (and removed by
# one refinement step), while it keeps gradients finite where a frame's rotation is
# undetermined (collinear frames), bounded by about 2 / (SOLVE_DAMPING |A|).
SOLVE_DAMPING = 1e-7
# What the backward runs (the tests and benchmarks switch it): "auto", the compiled op where it
# serves the device and else this torch code with solve_method's choice; "torch", this code with
# that choice; "dense", "structured" or "iterative", this code with that solve.
SOLVE_METHOD = "auto"
SOLVE_METHODS = ("auto", "torch", "dense", "structured", "iterative")
# The compiled op's own choice under "auto": "auto" (the cheapest solve per shape, its rule in
# csrc/core/gpa_implicit.h), "dense", "structured" or "iterative" (a benchmark switches it).
COMPILED_SOLVE = "auto"
_COMPILED_SOLVES = {"auto": 0, "dense": 1, "structured": 2, "iterative": 3}
_SOLVE_DTYPE = torch.float64


def negated_gauge_reduced_system(a, m, w, inv_W_point):
    """-A^T without frame 1 (the gauge omega_1 = 0), (B, 3F-3, 3F-3), where A = dg/domega:

        A_ik = delta_ik D_i - (sum_p b_kp b_ip^T - (b_ip . b_kp) I),   b_ip = w_ip a_ip / sqrt(W_p),
        D_i = sum_p w_ip (a_ip m_p^T - (m_p . a_ip) I)

    (from [a]x[b]x = b a^T - (a . b) I). The coupling part is one Gram product of the b's.
    At a converged fixed point -A^T is symmetric positive definite."""
    a, w = a[:, 1:], w[:, 1:]
    B, n_frames, P, _ = a.shape
    n = 3 * n_frames
    b = (w * inv_W_point.sqrt()[:, None, :])[..., None] * a
    flat = b.transpose(-1, -2).reshape(B, n, P)
    G = (flat @ flat.mT).view(B, n_frames, 3, n_frames, 3)  # G[i, x, k, y] = sum_p b_ip,x b_kp,y
    H = G.permute(0, 3, 2, 1, 4).reshape(B, n, n)  # block (i, k): sum_p b_kp b_ip^T
    H4 = H.view(B, n_frames, 3, n_frames, 3)
    H4.diagonal(dim1=2, dim2=4).sub_(G.diagonal(dim1=2, dim2=4).sum(-1)[..., None])
    D = torch.einsum("bfp,bfpx,bpy->bfxy", w, a, m)
    D.diagonal(dim1=-2, dim2=-1).sub_(torch.einsum("bfp,bfpx,bpx->bf", w, a, m)[..., None])
    H4.diagonal(dim1=1, dim2=3).sub_(D.permute(0, 3, 2, 1))  # - D_i^T on the diagonal blocks
    return H


def _dense_solve(H, u):
    """lambda with -H lambda = u (H = -A^T; H is consumed). Shifted by eps I for the Cholesky
    factorisation (LU takes over for items where it fails: a loosely converged input), then
    one refinement step against the unshifted system. The reference the structured solve is
    tested against, and its fallback."""
    frames = H.shape[-1] // 3
    diagonal_blocks = H.unflatten(-1, (frames, 3)).unflatten(-3, (frames, 3)).diagonal(dim1=-4, dim2=-2)
    eps = _shift(diagonal_blocks.flatten(-3).norm(dim=-1))
    H.diagonal(dim1=-2, dim2=-1).add_(eps[..., None])  # in place: these matrices are the big ones
    L, info = torch.linalg.cholesky_ex(H)
    cholesky_ok = bool((info == 0).all())

    def solve(rhs):  # (H + eps I)^{-1} rhs
        x = torch.cholesky_solve(rhs[..., None], L)[..., 0]
        if not cholesky_ok:
            x = torch.where((info == 0)[..., None], x, torch.linalg.solve(H, rhs))
        return x

    lam = -solve(u)
    residual = u + (H @ lam[..., None])[..., 0] - eps[..., None] * lam  # u - A^T lam, unshifted
    return lam - solve(residual)


def _shift(diagonal_norm):
    """eps = SOLVE_DAMPING |blockdiag(H)|_F, the shift of every solve (docs/gpa.md, "The shift"):
    the norm of H's 3x3 diagonal blocks, which every solve has at O(F P) cost (|H|_F itself
    would cost the structured and iterative solves a Gram product of their own)."""
    return SOLVE_DAMPING * diagonal_norm.clamp_min(torch.finfo(diagonal_norm.dtype).tiny)


# Backward-error bound of the structured and iterative solves: an item whose first solve leaves a
# residual above BACKWARD_ERROR * (|blockdiag(H)|_F |lambda| + |u|) goes to a direct solve. A
# backward-stable dense Cholesky leaves about 1e-16 in float64; Woodbury came within 3e-16 on
# converged problems (F 4..128, P 3..100, weights, zero and collinear frames), and the tests
# hold it to 1e-14, 100 times below this bound, on theirs.
BACKWARD_ERROR = 1e-12
# The iterative solve (conjugate gradients) stops once its residual is ITERATIVE_TOLERANCE times
# that scale, and gives up (for a direct solve) after ITERATIVE_MAX_STEPS steps.
ITERATIVE_TOLERANCE = 1e-16
ITERATIVE_MAX_STEPS = 100


def _cholesky3(D):
    """Closed-form Cholesky D = L L^T of symmetric 3x3 blocks (..., 3, 3), elementwise over the
    batch (one LAPACK call per 3x3 block would cost more than the whole solve). Returns the six
    entries (i00, i10, i11, i20, i21, i22) of L^{-1} (lower triangular) and whether D is positive
    definite. The entries are finite everywhere: a non-positive pivot is replaced by 1 and
    reported."""
    d00, d10, d11 = D[..., 0, 0], D[..., 1, 0], D[..., 1, 1]
    d20, d21, d22 = D[..., 2, 0], D[..., 2, 1], D[..., 2, 2]
    one = torch.ones_like(d00)
    l00 = torch.where(d00 > 0, d00, one).sqrt()
    l10, l20 = d10 / l00, d20 / l00
    p1 = d11 - l10 * l10
    l11 = torch.where(p1 > 0, p1, one).sqrt()
    l21 = (d21 - l20 * l10) / l11
    p2 = d22 - l20 * l20 - l21 * l21
    l22 = torch.where(p2 > 0, p2, one).sqrt()
    i00, i11, i22 = 1 / l00, 1 / l11, 1 / l22
    i10 = -l10 * i00 / l11
    i21 = -l21 * i11 / l22
    i20 = -(l20 * i00 + l21 * i10) / l22
    entries = (i00, i10, i11, i20, i21, i22)
    pd = (d00 > 0) & (p1 > 0) & (p2 > 0) & torch.isfinite(torch.stack(entries, -1)).all(-1)
    return entries, pd


def _lower_and_hats(entries):
    """From the entries of lower-triangular L^{-1}: L^{-1} (..., 3, 3) and the rows' cross-product
    matrices [l_x]x stacked over x, (..., 9, 3)."""
    i00, i10, i11, i20, i21, i22 = entries
    z = torch.zeros_like(i00)
    Linv = torch.stack((i00, z, z, i10, i11, z, i20, i21, i22), -1).unflatten(-1, (3, 3))
    hats = torch.stack((z, z, z, z, z, -i00, z, i00, z,  # [(i00, 0, 0)]x
                        z, z, i11, z, z, -i10, -i11, i10, z,  # [(i10, i11, 0)]x
                        z, -i22, i21, i22, z, -i20, -i21, i20, z), -1).unflatten(-1, (9, 3))
    return Linv, hats


def _matvec3(M, x):
    """M x for stacks of 3x3 matrices and 3-vectors."""
    return (M @ x[..., None])[..., 0]


class _Coupling:
    """The parts of the gauge-reduced system that the structured and iterative solves share:
    b_ip = w_ip a_ip / sqrt(W_p) of frames 2..F as rows ``bt`` (B, n, 3, P), the products with V
    (blocks V_ip = [b_ip]x) without forming V, the diagonal blocks ``Delta`` before the coupling,
    ``H_diag`` of H itself, and the shift ``eps`` with its scale ``norm_H`` = |blockdiag(H)|_F."""

    def __init__(self, a, m, w, W_point, u):
        B, F, P, _ = a.shape
        n = F - 1
        self.B, self.n, self.P = B, n, P
        dtype = u.dtype
        self.eye3 = eye3 = torch.eye(3, dtype=dtype, device=u.device)
        sqrt_W = W_point.sqrt()
        inv_sqrt_W = _safe_reciprocal(sqrt_W)
        scale = inv_sqrt_W[:, None, :] if w is None else w[:, 1:] * inv_sqrt_W[:, None, :]
        self.bt = bt = u.new_empty(B, n, 3, P)  # b_ip,x at [i, x, p]; written in this layout (and dtype) in one pass
        torch.mul(a[:, 1:].transpose(-1, -2), scale[:, :, None, :], out=bt)
        self.bt_rows = bt.view(B, 3 * n, P)
        self.bp = bt.permute(0, 3, 1, 2).reshape(B, P, 3 * n)  # b_ip,x at [p, (i, x)] (a view)
        M = (self.bt_rows @ (m * sqrt_W[..., None])).view(B, n, 3, 3)  # sum_p b_ip (sqrt(W_p) m_p)^T = M_i
        trM = M.diagonal(dim1=-2, dim2=-1).sum(-1)
        self.Delta = trM[..., None, None] * eye3 - M.mT  # the diagonal blocks of H before the coupling: -D_i^T
        E = bt @ bt.mT  # E_i = sum_p b_ip b_ip^T; H's diagonal blocks are Delta_i - (c_i I - E_i), c_i = tr E_i
        c = E.diagonal(dim1=-2, dim2=-1).sum(-1)
        self.H_diag = self.Delta - c[..., None, None] * eye3 + E
        self.norm_H = torch.linalg.vector_norm(self.H_diag, dim=(-3, -2, -1))
        self.eps = _shift(self.norm_H)
        self.Delta_s = 0.5 * (self.Delta + self.Delta.mT) + self.eps[:, None, None, None] * eye3

    def Vt(self, x):  # (V^T x)_p = sum_i [b_ip]x^T x_i = sum_i x_i x b_ip, (B, n, 3) -> (B, P, 3)
        return -(self.bp @ hat(x).view(self.B, 3 * self.n, 3))

    def V(self, t):  # (V t)_i = sum_p [b_ip]x t_p = sum_p b_ip x t_p, (B, P, 3) -> (B, n, 3)
        C = (self.bt_rows @ t).view(self.B, self.n, 3, 3)  # sum_p b_ip t_p^T
        return vee(C.mT - C)

    def residuals(self, u, lam0):
        """u + H lam0 against the unshifted system (refined against) and against the shifted
        symmetric one that the structured solve factors and the iterative one iterates on."""
        coupled = self.V(self.Vt(lam0))
        return u + _matvec3(self.Delta, lam0) - coupled, u + _matvec3(self.Delta_s, lam0) - coupled

    def vouched(self, u, lam0, factored):
        norm = lambda x: torch.linalg.vector_norm(x, dim=(-2, -1))  # noqa: E731
        return norm(factored) <= BACKWARD_ERROR * (self.norm_H * norm(lam0) + norm(u))


def structured_solve(a, m, w, W_point, u):
    """(lambda, ok): the gauge-reduced solve of _dense_solve(negated_gauge_reduced_system(...), u)
    in O(F P^2 + P^3) per sequence, by Woodbury on the 3P-dimensional coupling through the mean
    (docs/gpa.md, "implicit", "Structured solve").

    a (B, F, P, 3), m (B, P, 3), w (B, F, P) or None (all ones), W_point = sum_i w_ip (B, P),
    u (B, F-1, 3) (frames 2..F); everything is computed in u's dtype (a may be narrower: it is
    cast as it is read). Returns lambda (B, F-1, 3) and ok (B,): False for an item the
    structured solve cannot vouch for (a 3x3 diagonal block or the capacitance matrix not
    positive definite, a backward error above BACKWARD_ERROR, non-finite values); the
    caller solves those items densely.

    With b_ip = w_ip a_ip / sqrt(W_p) and V (3n x 3P) the matrix of blocks V_ip = [b_ip]x, the
    system is H = Delta - V V^T, Delta = blockdiag_i(tr(M_i) I - M_i^T), M_i = sum_p w_ip a_ip m_p^T.
    It is shifted by eps I (eps = SOLVE_DAMPING |blockdiag(H)|_F, as in _dense_solve) and factored as
    (Delta_s + eps I) = L L^T (Delta_s: the symmetric part; 3x3 closed form) and the capacitance
    S = I - Z^T Z, Z = L^{-1} V (3P x 3P Cholesky). V is never formed: V^T x and V t are two
    products with b; only Z (the size of V) is, for the one O(F P^2) product Z^T Z."""
    sys = _Coupling(a, m, w, W_point, u)
    B, n, P = sys.B, sys.n, sys.P
    entries, ok = _cholesky3(sys.Delta_s)
    ok = ok.all(-1)
    Linv, hats = _lower_and_hats(entries)
    N = Linv.mT @ Linv  # (Delta_s + eps I)^{-1}
    # Z_i = L_i^{-1} [b_ip]x for all p at once: row x of L^{-1} [b]x is (l_x x b)^T, so the 9 x P
    # block [(x, y), p] of Z_i is [l_x]x (stacked over x) times b_i^T.
    Z = (hats @ sys.bt).view(B, 3 * n, 3 * P)  # rows (i, x), columns (y, p)
    capacitance = torch.baddbmm(torch.eye(3 * P, dtype=u.dtype, device=u.device), Z.mT, Z, alpha=-1.0)
    LS, info = torch.linalg.cholesky_ex(capacitance)
    ok = ok & (info == 0)

    def solve(r):  # (Delta_s + eps I - V V^T)^{-1} r = N r + N V S^{-1} V^T N r   (Woodbury)
        y = _matvec3(N, r)
        t = sys.Vt(y).mT.reshape(B, 3 * P, 1)  # ordered (y, p) like the columns of Z
        s = torch.linalg.solve_triangular(LS.mT, torch.linalg.solve_triangular(LS, t, upper=False), upper=True)
        s = s.view(B, 3, P).mT
        return y + _matvec3(N, sys.V(s))

    lam0 = -solve(u)
    residual, factored = sys.residuals(u, lam0)
    lam = lam0 - solve(residual)
    ok = ok & sys.vouched(u, lam0, factored)
    return lam, ok & torch.isfinite(lam).all(-1).all(-1)


def _conjugate_gradients(sys, apply_Ninv, rhs, stop, stop_x):
    """x with (Delta_s - V V^T) x = rhs (Delta_s shifted) for every item, by conjugate gradients
    from 0 preconditioned by ``apply_Ninv``; an item stops once its updated residual is at most
    stop + stop_x |x| (per item), and (x, converged) comes back after ITERATIVE_MAX_STEPS steps at
    most. Stopped items are frozen, so each item's iterates are those of its own run. Also returns
    each item's step count."""
    norm = lambda v: torch.linalg.vector_norm(v, dim=(-2, -1))  # noqa: E731
    x = torch.zeros_like(rhs)
    r = rhs.clone()
    done = norm(r) <= stop
    ok = torch.ones_like(done)
    steps = torch.zeros(done.shape, dtype=torch.int64, device=done.device)
    z = apply_Ninv(r)
    d = z.clone()
    rz = (r * z).sum((-2, -1))
    for _ in range(ITERATIVE_MAX_STEPS):
        if bool(done.all()):
            break
        q = _matvec3(sys.Delta_s, d) - sys.V(sys.Vt(d))
        curvature = (d * q).sum((-2, -1))
        ok = ok & (done | ((curvature > 0) & (rz > 0)))
        live = (~done & ok)[:, None, None]
        alpha = torch.where(live[:, 0, 0], rz / torch.where(curvature > 0, curvature, 1.0), 0.0)[:, None, None]
        x = torch.where(live, x + alpha * d, x)
        r = torch.where(live, r - alpha * q, r)
        steps += live[:, 0, 0]
        done = done | (live[:, 0, 0] & (norm(r) <= stop + stop_x * norm(x)))
        z = apply_Ninv(r)
        rz_next = (r * z).sum((-2, -1))
        beta = torch.where(rz != 0, rz_next / torch.where(rz != 0, rz, 1.0), 0.0)[:, None, None]
        rz = rz_next
        d = z + beta * d
    return x, done & ok & torch.isfinite(x).all(-1).all(-1), steps


def iterative_solve(a, m, w, W_point, u, *, return_steps: bool = False):
    """(lambda, ok): the gauge-reduced solve of structured_solve by conjugate gradients, O(F P)
    per step (docs/gpa.md, "implicit", "Iterative solve"): on the same shifted symmetric system,
    preconditioned by its 3x3 diagonal blocks (sym(H_ii) + eps I, closed-form Cholesky), to a
    residual of ITERATIVE_TOLERANCE (|blockdiag(H)|_F |lambda| + |u|), then the same refinement
    step against the unshifted system. ok is False for an item it cannot vouch for (a diagonal
    block not positive definite, no convergence within ITERATIVE_MAX_STEPS steps, a true backward
    error above BACKWARD_ERROR, non-finite values); the caller solves those items directly.
    With ``return_steps`` also the steps each item took, both solves together (the benchmark
    benchmarks/implicit_iterations.py reports them)."""
    sys = _Coupling(a, m, w, W_point, u)
    entries, ok = _cholesky3(0.5 * (sys.H_diag + sys.H_diag.mT) + sys.eps[:, None, None, None] * sys.eye3)
    ok = ok.all(-1)
    Linv, _ = _lower_and_hats(entries)
    N = Linv.mT @ Linv
    apply_Ninv = lambda r: _matvec3(N, r)  # noqa: E731
    norm = lambda v: torch.linalg.vector_norm(v, dim=(-2, -1))  # noqa: E731
    norm_u = norm(u)
    lam0, converged, steps = _conjugate_gradients(sys, apply_Ninv, -u, ITERATIVE_TOLERANCE * norm_u,
                                                  ITERATIVE_TOLERANCE * sys.norm_H)
    residual, factored = sys.residuals(u, lam0)
    scale = sys.norm_H * norm(lam0) + norm_u
    # A non-finite u or lambda makes the stopping bounds infinite, which x = 0 would meet.
    ok = ok & converged & sys.vouched(u, lam0, factored) & torch.isfinite(scale)
    correction, converged, refinement_steps = _conjugate_gradients(sys, apply_Ninv, residual,
                                                                   ITERATIVE_TOLERANCE * scale, torch.zeros_like(scale))
    lam = lam0 - correction
    ok = ok & converged & torch.isfinite(lam).all(-1).all(-1)
    return (lam, ok, steps + refinement_steps) if return_steps else (lam, ok)


STRUCTURED_CHUNK_BYTES = 6 * 2**20


def solve_method(F: int, P: int, method: str = "auto", B: int = 64) -> str:
    """The solve that ``method`` ("auto", "dense", "structured" or "iterative") means for B
    sequences of F frames of P points: "auto" is the iterative solve wherever there is a system
    (F > 1; it was the fastest of the three here too at every F measured,
    benchmarks/results/implicit_scaling_cpu_time.md), and its fallback for the items it cannot
    vouch for is the dense solve. (The compiled op falls back to the cheaper direct solve by
    its own rule, csrc/core/gpa_implicit.h.)"""
    if method not in ("auto", "dense", "structured", "iterative"):
        raise ValueError(f"method must be 'auto', 'dense', 'structured' or 'iterative'; got {method!r}")
    if method == "auto":
        return "iterative" if F > 1 else "dense"
    return method


def solve_gauge_reduced(a, m, w, W_point, u, method: str = "auto"):
    """lambda (B, F-1, 3) with A^T lambda = u on frames 2..F (omega_1 = 0), computed in u's
    dtype (m, w and W_point in it too; a may be narrower).

    method: "dense" (_dense_solve of the assembled (3F-3)^2 system), "structured" (Woodbury),
    "iterative" (conjugate gradients; for both, the items it cannot vouch for, and only those,
    are then solved densely) or "auto" (solve_method: the iterative one)."""
    B, F, P, _ = a.shape
    picked = solve_method(F, P, method, B)
    if picked == "iterative":
        lam, ok = iterative_solve(a, m, w, W_point, u)
        bad = (~ok).nonzero()[:, 0]
        if bad.numel() == 0:
            return lam
    elif picked == "structured":
        # In batch chunks whose Z (9 (F-1) P numbers a sequence) stays near STRUCTURED_CHUNK_BYTES:
        # the per-chunk working set then stays in cache (measured, B = 256, P = 17: 15-20 % faster
        # at F = 64 and 128, the same at F = 32).
        chunk = max(8, STRUCTURED_CHUNK_BYTES // (9 * (F - 1) * P * u.element_size()))
        parts = [structured_solve(a[i:i + chunk], m[i:i + chunk], None if w is None else w[i:i + chunk],
                                  W_point[i:i + chunk], u[i:i + chunk]) for i in range(0, B, chunk)]
        lam, ok = parts[0] if len(parts) == 1 else (torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]))
        bad = (~ok).nonzero()[:, 0]
        if bad.numel() == 0:
            return lam
        lam = lam.clone()
    else:
        lam, bad = torch.empty_like(u), None
    idx = slice(None) if bad is None else bad
    a_idx = a[idx].to(u.dtype)
    weights = torch.ones_like(a_idx[..., 0]) if w is None else w[idx]
    H = negated_gauge_reduced_system(a_idx, m[idx], weights, _safe_reciprocal(W_point[idx]))
    lam[idx] = _dense_solve(H, u[idx].reshape(-1, 3 * (F - 1))).view(-1, F - 1, 3)
    return lam


def implicit_vjp(w, a, R, t, m, g_aligned, g_R, g_t, g_mean, center: bool, method: str = "auto"):
    """dL/dS for L depending on (aligned a, rotations R, translations t, mean m) at the fixed point.

    O(F P) work in the inputs' dtype around the float64 solve (solve_gauge_reduced with
    ``method``). Per-frame
    3x3 products are matrix products, not cross products of broadcast tensors, and the
    translations' R_i c_i is -t_i (scale=False), so the centroids are not recomputed."""
    B, F, P, _ = a.shape
    w, keep = zero_weight_masks(w)
    if w is None:
        W_point = a.new_full((B, P), float(F))
        W_frame = a.new_full((B, F), float(P))
    else:
        W_point, W_frame = w.sum(-2), w.sum(-1)
    inv_W_point = _safe_reciprocal(W_point)
    v = g_aligned
    if g_mean is not None:  # m_p = sum_k w_kp a_kp / W_p
        g_m = (g_mean * inv_W_point[..., None])[:, None]
        g_m = g_m.expand(B, F, P, 3) if w is None else w[..., None] * g_m
        v = g_m if v is None else v + g_m
    u = a.new_zeros(B, F, 3)
    a_used = a if keep is None or v is None else masked(keep | (v != 0).any(-1), a)  # unused masked outputs: nothing
    a = masked(keep, a)  # every other use of a is weighted
    if v is not None:  # dL/domega_i through a_ip = R_i x_ip: sum_p a_ip x v_ip = vee(C^T - C)
        C = a_used.mT @ v
        u = vee(C.mT - C)
    if g_R is not None:  # dR_i = [omega_i]x R_i
        u = u + vee(g_R @ R.mT - R @ g_R.mT)
    g_c = None
    if g_t is not None and center:  # t_i = -R_i c_i
        u = u + torch.linalg.cross(t, g_t)
        g_c = -_matvec3(R.mT, g_t)
    lam = torch.zeros_like(u)
    if F > 1:
        f64 = dict(dtype=_SOLVE_DTYPE if a.device.type != "mps" else a.dtype)  # MPS has no float64
        lam[:, 1:] = solve_gauge_reduced(a, m.to(**f64), None if w is None else w.to(**f64),
                                         W_point.to(**f64), u[:, 1:].to(**f64), method).to(a.dtype)
    # g_X_kp = R_k^T (v_kp - (B^T lambda)_kp), (B^T lambda)_kp = w_kp (m_p x lambda_k - z_p),
    # z_p = sum_i w_ip a_ip x lambda_i / W_p. As rows: (m_p x lambda_k)^T R_k = m_p^T [lambda_k]x R_k
    # and (a x lambda)^T = a^T [lambda]x, so every term is a matrix product.
    hat_lam = hat(lam)
    Phi = hat_lam @ R
    wa = a if w is None else w[..., None] * a
    z = (wa.transpose(1, 2).reshape(B, P, 3 * F) @ hat_lam.view(B, 3 * F, 3)) * inv_W_point[..., None]
    coefficients = [z, m]  # g_X_kp = v_kp R_k + w_kp [z_p, m_p] [R_k; -Phi_k]
    blocks = [R, -Phi]
    if center:  # then through the centring: + (w_kp / W_k) (g_c,k - sum_q g_X_kq)
        wz, wm = (z.sum(-2)[:, None], m.sum(-2)[:, None]) if w is None else (w @ z, w @ m)
        sum_gX = _matvec3(R.mT, wz) - _matvec3(Phi.mT, wm)  # sum_q w_kq [z_q, m_q] [R_k; -Phi_k]
        if v is not None:
            sum_gX = sum_gX + _matvec3(R.mT, v.sum(-2))
        h = -sum_gX if g_c is None else g_c - sum_gX
        coefficients.append(a.new_ones(B, P, 1))
        blocks.append((h * _safe_reciprocal(W_frame)[..., None])[:, :, None, :])
    Q = torch.cat(blocks, -2)  # (B, F, 6 or 7, 3): all frames in one (P x 7)(7 x 3F) product per sequence
    Y = torch.cat(coefficients, -1) @ Q.transpose(1, 2).reshape(B, Q.shape[-2], 3 * F)
    Y = Y.view(B, P, F, 3).transpose(1, 2)
    if w is not None:
        Y = w[..., None] * Y
    return Y if v is None else Y + v @ R


def torch_backward(w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean, center: bool, method: str = "auto"):
    """dL/dS by this module's torch code (the reference of the op gpa_implicit_backward).

    The system is quadratic in the points: it is solved on the points times an exact power of
    two per sequence, so that it neither over- nor underflows at any magnitude. The VJP is
    unchanged when aligned, t and mean are scaled by d and g_R by d too (R is scale-free, so its
    derivative in the points scales by 1/d)."""
    down, _ = exact_unit(aligned, None if w is None else w != 0)
    d = down[:, None, None, None]
    return implicit_vjp(w, aligned * d, R, t * d[:, 0], mean * d[:, 0], g_aligned,
                        None if g_R is None else g_R * d, g_t, g_mean, center, method)


COMPILED_OP = "gpa_implicit_backward"


def backward_vjp(w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean, center: bool):
    """dL/dS as SOLVE_METHOD says: the compiled op where it serves the device (and the torch
    code, with the dense solve, for the sequences it leaves unsolved), else the torch code.
    For 2-D points (the op's 2-D core, csrc/core/gpa_implicit2d.h) the torch code is
    gpa_implicit_nd's, whatever SOLVE_METHOD names but "auto"."""
    if SOLVE_METHOD not in SOLVE_METHODS:
        raise ValueError(f"SOLVE_METHOD must be one of {SOLVE_METHODS}; got {SOLVE_METHOD!r}")
    if aligned.shape[-1] == 2:
        from .gpa_implicit_nd import torch_backward as nd_backward  # lazy: it imports this module
        fallback = lambda *args: nd_backward(*args, center)  # noqa: E731
    else:
        fallback = lambda *args: torch_backward(*args, center, "dense")  # noqa: E731
    if SOLVE_METHOD != "auto" or not _library.serves_compiled(COMPILED_OP, aligned.device):
        if aligned.shape[-1] == 2:
            return fallback(w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean)
        method = "auto" if SOLVE_METHOD in ("auto", "torch") else SOLVE_METHOD
        return torch_backward(w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean, center, method)
    g_S, solved = torch.ops.procrustes.gpa_implicit_backward(aligned, w, R, t, mean, g_aligned, g_R, g_t, g_mean,
                                                            center, _COMPILED_SOLVES[COMPILED_SOLVE])
    if not bool(solved.all()):  # no compiled solve could vouch for them (or their input is not finite)
        bad = (solved == 0).nonzero()[:, 0]
        pick = lambda x: None if x is None else x[bad]  # noqa: E731
        g_S[bad] = fallback(*(pick(x) for x in (w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean)))
    return g_S


class _ImplicitGPA(torch.autograd.Function):
    """Returns the forward's outputs unchanged and attaches the implicit backward (any D)."""

    @staticmethod
    def forward(ctx, S, w, center, aligned, R, t, s, mean, n_iter, converged):
        ctx.center = center
        ctx.save_for_backward(S, w, aligned, R, t, mean)
        ctx.mark_non_differentiable(s, n_iter, converged)
        ctx.set_materialize_grads(False)  # unused outputs' cotangents stay None: no zeros to make and read
        return aligned, R, t, s, mean, n_iter, converged

    @staticmethod
    def backward(ctx, g_aligned, g_R, g_t, g_s, g_mean, g_n, g_c):
        S, w, aligned, R, t, mean = ctx.saved_tensors
        if S.shape[-1] in (2, 3):  # the compiled op where it serves the device
            vjp = backward_vjp
        else:  # so(D) in place of the cross products, a dense solve
            from .gpa_implicit_nd import torch_backward as vjp  # lazy: it imports this module
        with torch.no_grad():  # first order only: a second derivative is refused, not approximated
            g_S = vjp(w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean, ctx.center)
        g_S = refuse_double_backward(g_S.to(S.dtype), "implicit", S, g_aligned, g_R, g_t, g_mean)
        return (g_S,) + (None,) * 9


def implicit(S, w, fixed_point, options):
    """The fused forward's outputs ``fixed_point`` with the implicit backward attached (exact
    derivative of the converged fixed point; scale=False). Weights receive no gradient in this
    mode: gpa() refuses weights that require grad (the registry's ``weight_grad=False``).
    2-D points get the compiled op's 2-D instance (backward_vjp); points of any other dimension
    than 2 and 3 the VJP of procrustes/gpa_implicit_nd.py (so(D) in place of the cross products,
    a dense solve)."""
    return _ImplicitGPA.apply(S, w, bool(options.center), *fixed_point)
