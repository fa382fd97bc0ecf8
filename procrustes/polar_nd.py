r"""The special polar factor in any dimension D >= 2: the rotation R in SO(D) (or O(D)) that
maximises tr(R^T M). D = 3 and D = 2 run compiled ops (procrustes.polar); this module serves
every other D, in torch, with the same contract (docs/derivations.md, section 6). Its 2-D closed
form stays the reference kernel of the 2-D op (procrustes/ops/special_procrustes2d.py) and serves
devices without the op (MPS).

Forward: D = 2 in closed form, R = rot(atan2(M10 - M01, M00 + M11)) (exact, and no SVD);
other D by LAPACK's SVD, R = U diag(1, ..., 1, d) V^T with d = sign(det(U V^T)). Everything
is computed in float64 (float32 and half inputs too; MPS, which has no float64, in float32).

Derivatives, from M = R Y with Y = R^T M symmetric: a perturbation dR = R W (W skew) solves
W Y + Y W = R^T dM - dM^T R. The map L(W) = W Y + Y W is symmetric on skew matrices, with
eigenvalues sigma'_i + sigma'_j (sigma' the det-corrected singular values), so

    dR = R L^{-1}(R^T dM - dM^T R),        dL/dM = 2 R L^{-1}(skew(R^T G)),   G = dL/dR,

with L^{-1} damped to L (L^2 + eps^2)^{-1}, eps = 1e-5 |M|_F, exactly as the 3x3 kernel damps
1 / (sigma'_i + sigma'_j): finite where R is not determined (rank-deficient M, M = 0). L is
assembled in an orthonormal basis of the D (D - 1) / 2 skew matrices from R and M only, so the
backward is a smooth function of (G, M) and differentiates again (double backward, forward
over reverse); for D = 2 it is the scalar tr(Y).
"""
from __future__ import annotations

import torch

from .reference import _nan_where

DAMPING = 1e-5  # relative to |M|_F, as the 3x3 kernel's (docs/derivations.md, section 2)


def solve_dtype(device: torch.device) -> torch.dtype:
    return torch.float32 if device.type == "mps" else torch.float64


def skew_basis(D: int, dtype, device) -> torch.Tensor:
    """(m, D, D), m = D (D - 1) / 2: (E_ij - E_ji) / sqrt(2) for i < j, orthonormal in the
    Frobenius inner product. Built by torch ops on each call (a cached tensor would be a
    constant that torch.compile's fake tensors reject)."""
    i, j = torch.triu_indices(D, D, 1, device=device)
    a = torch.arange(i.numel(), device=device)
    B = torch.zeros(i.numel(), D, D, dtype=dtype, device=device)
    B[a, i, j] = 2 ** -0.5
    B[a, j, i] = -(2 ** -0.5)
    return B


def _rotation_2d(M: torch.Tensor, allow_reflection: bool) -> torch.Tensor:
    """The closed form in 2-D: the best rotation by theta = atan2(M10 - M01, M00 + M11) (whose
    objective is the hypotenuse of those two), or with reflections allowed the best reflection
    [[c, s], [s, -c]], phi = atan2(M10 + M01, M00 - M11), where its objective is larger. M = 0
    gives the identity (atan2(0, 0) = 0)."""
    a, b = M[..., 0, 0] + M[..., 1, 1], M[..., 1, 0] - M[..., 0, 1]
    theta = torch.atan2(b, a)
    c, s = torch.cos(theta), torch.sin(theta)
    R = torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)
    if not allow_reflection:
        return R
    p, q = M[..., 0, 0] - M[..., 1, 1], M[..., 1, 0] + M[..., 0, 1]
    phi = torch.atan2(q, p)
    cr, sr = torch.cos(phi), torch.sin(phi)
    F = torch.stack((torch.stack((cr, sr), -1), torch.stack((sr, -cr), -1)), -2)
    use_reflection = torch.hypot(p, q) > torch.hypot(a, b)
    return torch.where(use_reflection[..., None, None], F, R)


def svd_factors(M: torch.Tensor, allow_reflection: bool):
    """(R, U', sigma', V) with M = U' diag(sigma') V^T and R = U' V^T: LAPACK's SVD with the last
    column of U and the last singular value negated where det(U V^T) < 0 (unless reflections
    are allowed), so that sigma' are the det-corrected singular values. Non-finite items are NaN
    (they are solved as I first: LAPACK would otherwise fail on the whole batch)."""
    D = M.shape[-1]
    bad = ~torch.isfinite(M).flatten(-2).all(-1)
    eye = torch.eye(D, dtype=M.dtype, device=M.device).expand_as(M)
    U, S, Vh = torch.linalg.svd(torch.where(bad[..., None, None], eye, M))
    if not allow_reflection:
        d = torch.where(torch.linalg.det(U @ Vh) < 0, -1.0, 1.0).to(M.dtype)
        U = torch.cat((U[..., :-1], U[..., -1:] * d[..., None, None]), -1)
        S = torch.cat((S[..., :-1], S[..., -1:] * d[..., None]), -1)
    return tuple(_nan_where(bad, x) for x in (U @ Vh, U, S, Vh.mT))


def _rotation_svd(M: torch.Tensor, allow_reflection: bool) -> torch.Tensor:
    return svd_factors(M, allow_reflection)[0]


def rotation_factor(M: torch.Tensor, allow_reflection: bool) -> torch.Tensor:
    """The forward alone (no graph): (..., D, D) rotations for (..., D, D) matrices."""
    if M.shape[-1] == 2:
        return _rotation_2d(M, allow_reflection)
    return _rotation_svd(M, allow_reflection)


def damped_skew_solve(Y: torch.Tensor, C: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """W = L (L^2 + eps^2)^{-1} C for L(W) = W Y + Y W on skew matrices (Y symmetric, C skew),
    batched. Solved in the orthonormal skew basis after scaling by c = |Y|_F (detached: the
    scale cancels exactly), so that the squares neither under- nor overflow. A non-finite item
    gives NaN, alone (it is solved as 0 first: LAPACK would fail on the whole batch); eps = 0
    (M = 0, so Y = 0 and L = 0) gives W = 0."""
    D = Y.shape[-1]
    B = skew_basis(D, Y.dtype, Y.device)
    bad = ~(torch.isfinite(Y).flatten(-2).all(-1) & torch.isfinite(C).flatten(-2).all(-1) & torch.isfinite(eps))
    zero = torch.zeros((), dtype=Y.dtype, device=Y.device)
    Y = torch.where(bad[..., None, None], zero, Y)
    C = torch.where(bad[..., None, None], zero, C)
    eps = torch.where(bad, zero, eps)
    c = torch.linalg.matrix_norm(Y).detach()
    c = torch.where(c > 0, c, torch.ones_like(c))
    Yn = Y / c[..., None, None]
    epsn = eps / c
    images = B @ Yn[..., None, :, :] + Yn[..., None, :, :] @ B  # L(B_b), (..., m, D, D)
    L = torch.einsum("aij,...bij->...ab", B, images)
    rhs = torch.einsum("aij,...ij->...a", B, C)
    m = B.shape[0]
    shift2 = torch.where(epsn > 0, epsn * epsn, torch.ones_like(epsn))  # eps = 0 only where L = 0
    Q = L @ L + shift2[..., None, None] * torch.eye(m, dtype=Y.dtype, device=Y.device)
    w = (L @ torch.linalg.solve(Q, rhs[..., None]))[..., 0] / c[..., None]
    return _nan_where(bad, torch.einsum("...a,aij->...ij", w, B))


def _unit_scale(M: torch.Tensor) -> torch.Tensor:
    """The power of two s (...,) that brings max |M| into [0.5, 1) (1 for M = 0 or non-finite):
    L and eps are linear in M, so L_M^{-1} = s L_{sM}^{-1} exactly, and |M|_F and the squares
    in the solve stay in range at any magnitude (1e-300 or 1e300)."""
    top = M.detach().abs().flatten(-2).amax(-1)
    usable = torch.isfinite(top) & (top > 0)
    _, exponent = torch.frexp(torch.where(usable, top, torch.ones_like(top)))
    return torch.where(usable, torch.ldexp(torch.ones_like(top), -exponent), torch.ones_like(top))


def _skew_solve_of(M: torch.Tensor, R: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """L_M^{-1}(C), damped with eps = DAMPING |M|_F, for Y = sym(R^T M)."""
    s = _unit_scale(M)[..., None, None]
    Y = R.mT @ (M * s)
    Y = 0.5 * (Y + Y.mT)
    return damped_skew_solve(Y, C, DAMPING * torch.linalg.matrix_norm(M * s)) * s


def polar_vjp(M: torch.Tensor, R: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """dL/dM = 2 R L^{-1}(skew(R^T G)), damped; smooth in (G, M) given the differentiable R."""
    K = R.mT @ G
    return 2.0 * R @ _skew_solve_of(M, R, 0.5 * (K - K.mT))


def polar_jvp(M: torch.Tensor, R: torch.Tensor, dM: torch.Tensor) -> torch.Tensor:
    """dR = R L^{-1}(R^T dM - dM^T R), damped."""
    K = R.mT @ dM
    return R @ _skew_solve_of(M, R, K - K.mT)


class _SpecialProcrustesNDReverse(torch.autograd.Function):
    """Reverse mode only: what torch.compile traces (Dynamo cannot trace a custom JVP), as the
    3-D ops do under compilation (docs/derivations.md, section 5)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(M, allow_reflection):
        return rotation_factor(M, allow_reflection)

    @staticmethod
    def setup_context(ctx, inputs, output):
        M, _ = inputs
        ctx.save_for_backward(M, output)
        ctx.save_for_forward(M, output)

    @staticmethod
    def backward(ctx, G):
        M, R = ctx.saved_tensors
        return polar_vjp(M, R, G), None


class _SpecialProcrustesND(_SpecialProcrustesNDReverse):
    """Every autodiff mode: reverse (any order), forward, and the torch.func transforms."""

    @staticmethod
    def jvp(ctx, dM, _):
        from .ops._functional import refuse_forward_over_forward  # lazy: procrustes.ops imports procrustes

        refuse_forward_over_forward("special_procrustes")  # the saved R carries no outer tangent
        M, R = ctx.saved_tensors
        return polar_jvp(M, R, dM)


def pair_reciprocals(sigma_p: torch.Tensor) -> torch.Tensor:
    """d(sigma'_i + sigma'_j) = t / (t^2 + eps^2), eps = DAMPING |sigma'| (= DAMPING |M|_F), as a
    (..., D, D) matrix; evaluated on sigma' / c, c = max |sigma'| (exact scaling, so the squares
    stay in range), and 0 where t = eps = 0 (M = 0)."""
    c = sigma_p.detach().abs().amax(-1, keepdim=True)
    c = torch.where(c > 0, c, torch.ones_like(c))
    sn = sigma_p / c
    t = sn[..., :, None] + sn[..., None, :]
    eps = DAMPING * torch.linalg.vector_norm(sn, dim=-1)[..., None, None]
    den = t * t + eps * eps
    return t / torch.where(den > 0, den, torch.ones_like(den)) / c[..., None]


def factored_vjp(G, U, sigma_p, V):
    """dL/dM = U' [(H - H^T) o d(sigma'_i + sigma'_j)] V^T, H = U'^T G V (section 2's form)."""
    H = U.mT @ G @ V
    return U @ ((H - H.mT) * pair_reciprocals(sigma_p)) @ V.mT


def factored_jvp(dM, U, sigma_p, V):
    """dR = U' [(E - E^T) o d(sigma'_i + sigma'_j)] V^T, E = U'^T dM V."""
    E = U.mT @ dM @ V
    return U @ ((E - E.mT) * pair_reciprocals(sigma_p)) @ V.mT


class _FactoredPolarVJP(torch.autograd.Function):
    """The first-order VJP from the saved SVD factors, O(D^3) per item. Its own derivatives
    (double backward, forward over reverse) differentiate the basis-free form polar_vjp, which
    is smooth in (G, M) where the factors are not (repeated singular values)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(G, M, U, sigma_p, V, allow_reflection):
        return factored_vjp(G, U, sigma_p, V)

    @staticmethod
    def setup_context(ctx, inputs, output):
        G, M, _, _, _, allow_reflection = inputs
        ctx.allow_reflection = allow_reflection
        ctx.save_for_backward(G, M)
        ctx.save_for_forward(G, M)

    @staticmethod
    def _smooth(ctx):
        reflect = ctx.allow_reflection
        return lambda G, M: polar_vjp(M, _SpecialProcrustesND.apply(M, reflect), G)

    @staticmethod
    def backward(ctx, gg):
        G, M = ctx.saved_tensors
        _, pull = torch.func.vjp(_FactoredPolarVJP._smooth(ctx), G, M)
        dG, dM = pull(gg)
        return dG, dM, None, None, None, None

    @staticmethod
    def jvp(ctx, dG, dM, *_):
        from .ops._functional import linearized  # lazy: procrustes.ops imports procrustes

        G, M = ctx.saved_tensors
        dG = torch.zeros_like(G) if dG is None else dG
        dM = torch.zeros_like(M) if dM is None else dM
        (out,) = linearized(_FactoredPolarVJP._smooth(ctx), (G, M), (dG, dM))
        return out


class _FactoredPolar(torch.autograd.Function):
    """D >= 3: R by LAPACK's SVD, with the factors saved, so that the first-order derivatives
    cost O(D^3) per item instead of the basis-free form's O(D^6) (the assembled m x m map L)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(M, allow_reflection):
        return svd_factors(M, allow_reflection)

    @staticmethod
    def setup_context(ctx, inputs, output):
        M, allow_reflection = inputs
        ctx.allow_reflection = allow_reflection
        ctx.mark_non_differentiable(*output[1:])
        ctx.save_for_backward(M, *output[1:])
        ctx.save_for_forward(M, *output[1:])

    @staticmethod
    def backward(ctx, G, *_):
        M, U, sigma_p, V = ctx.saved_tensors
        return _FactoredPolarVJP.apply(G, M, U, sigma_p, V, ctx.allow_reflection), None

    @staticmethod
    def jvp(ctx, dM, _):
        from .ops._functional import refuse_forward_over_forward  # lazy: procrustes.ops imports procrustes

        refuse_forward_over_forward("special_procrustes")
        _, U, sigma_p, V = ctx.saved_tensors
        return factored_jvp(dM, U, sigma_p, V), None, None, None


def special_procrustes_nd(M: torch.Tensor, allow_reflection: bool = False) -> torch.Tensor:
    """(..., D, D) -> (..., D, D) rotations, computed in float64 (solve_dtype) and returned in
    M's dtype. Non-finite items are NaN, alone."""
    compute = solve_dtype(M.device)
    if torch.compiler.is_compiling():
        return _SpecialProcrustesNDReverse.apply(M.to(compute), bool(allow_reflection)).to(M.dtype)
    if M.shape[-1] == 2:
        return _SpecialProcrustesND.apply(M.to(compute), bool(allow_reflection)).to(M.dtype)
    return _FactoredPolar.apply(M.to(compute), bool(allow_reflection))[0].to(M.dtype)
