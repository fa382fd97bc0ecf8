"""Pure-PyTorch GPA loop: the oracle for the fused kernel, the reference kernel of the ``gpa``
op (procrustes/ops/gpa.py), and (run for a fixed iteration count with autograd on) the
``unroll`` backward mode.

Same algorithm, gauge, stopping test, zero-weight masks and exact rescaling as
csrc/core/gpa.h; see docs/gpa.md.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch

from .reference import _safe_reciprocal, masked, special_procrustes_svd, zero_weight_masks


def special_polar(C: torch.Tensor) -> torch.Tensor:
    """Batched nearest rotations (..., D, D), differentiable in every mode: the library op for
    D = 3, procrustes.polar_nd for any other D."""
    if C.shape[-1] != 3:
        from .polar_nd import special_procrustes_nd

        return special_procrustes_nd(C)
    from .ops.special_procrustes import special_procrustes  # lazy: procrustes.ops imports this module

    return special_procrustes(C.reshape(-1, 3, 3), False)[0].reshape(C.shape)


def svd_polar(C: torch.Tensor) -> torch.Tensor:
    """Batched nearest rotations by torch.linalg.svd: with it the loop is pure PyTorch (the
    benchmark baseline and an oracle independent of the extension)."""
    return special_procrustes_svd(C.reshape(-1, 3, 3))[0].reshape(C.shape)


def centre_frames(S, w, center: bool):
    """Weighted centroids c (B, F, 3) and the frames centred on them, X = S - c (B, F, P, 3).
    The centroids see only the points of non-zero weight (zero weights are masks); X holds
    every given point, masked ones included (NaN there if they are NaN): mask it before any
    weighted sum (``masked``), and pass it to ``pose_outputs`` for the per-point output."""
    keep = w != 0
    W_frame = w.sum(-1)
    inv = _safe_reciprocal(W_frame) if center else torch.zeros_like(W_frame)
    c = (w[..., None] * masked(keep, S)).sum(-2) * inv[..., None]
    return c, S - c[..., None, :]


# Run eagerly under torch.compile: Inductor (torch 2.13) generates C++ that does not compile for
# this frexp / clamp / ldexp chain on float64 (a Vectorized<int> where VectorizedN<int, 2> is
# expected), and the result is a per-sequence constant anyway.
@torch.compiler.disable
def exact_unit(S, keep):
    """(down, up) per sequence (B,): the power of two with max |x| * down in [0.5, 1) over the
    unmasked coordinates of S (B, F, P, 3), and up = 1 / down exactly; (1, 1) for all-zero or
    non-finite sequences. As csrc/core/exact_scale.h: the iteration runs on down * x, so its
    squared sums neither over- nor underflow at any magnitude, and multiplying by a power of
    two rounds nothing. Constants (no gradient): the outputs scale back exactly."""
    with torch.no_grad():
        x = S.detach() if keep is None else masked(keep, S.detach())
        largest = x.abs().flatten(1).amax(-1)
        valid = torch.isfinite(largest) & (largest > 0)
        _, e = torch.frexp(torch.where(valid, largest, torch.ones_like(largest)))
        limit = int(torch.finfo(S.dtype).max).bit_length() - 4  # 1020 in float64, like the kernel
        e = torch.where(valid, e, torch.zeros_like(e)).clamp(-limit, limit)
        one = torch.ones_like(largest)
        return torch.ldexp(one, -e), torch.ldexp(one, e)


def stopping_threshold(tol: float, norm2, w, dims: int = 3):
    """tol times the squared size of each sequence's data, sum_ip w_ip |x~_ip|^2 / (D sum_ip
    w_ip) (0 when it has no weight; D = 3 unless given): what the mean squared change of the
    reference per coordinate is compared with (csrc/core/gpa.h, gpa_threshold)."""
    total_w = w.sum((-2, -1))
    size2 = norm2.sum(-1) / torch.where(total_w > 0, float(dims) * total_w, torch.ones_like(total_w))
    return torch.where(total_w > 0, tol * size2, torch.zeros_like(size2))


def gower_rescale(s, norm2):
    """Common factor so that sum_i s_i^2 |x~_i|^2 = sum_i |x~_i|^2 (stops the scales collapsing)."""
    after = (s * s * norm2).sum(-1, keepdim=True)
    before = norm2.sum(-1, keepdim=True)
    k = torch.where(after > 0, torch.sqrt(before * _safe_reciprocal(after)), torch.ones_like(after))
    return s * k


def fit_frames(X, w, M, norm2, scale: bool, polar):
    """Rotation (and scale) of every frame onto the reference M (B, P, 3); X must be 0 at
    masked points (``masked``)."""
    C = torch.einsum("bfp,bpi,bfpj->bfij", w, M, X)
    R = polar(C)
    if not scale:
        return R, torch.ones_like(norm2)
    s = torch.where(norm2 > 0, (R * C).sum((-2, -1)) * _safe_reciprocal(norm2), torch.ones_like(norm2))
    return R, gower_rescale(s, norm2)


class _PoseWithMasks(torch.autograd.Function):
    """aligned = s R x~ for every point, masked ones included (from their given coordinates).
    One rule in the backward: a masked point whose cotangent is exactly 0 adds exactly nothing
    to the gradients of R and s (not 0 * NaN), so an unused masked output never poisons its
    frame; otherwise it is the plain derivative. The backward is made of differentiable ops, so
    it can be differentiated again (the ops' double backward)."""

    # New-style (setup_context, jvp, vmap rule), so that torch.func transforms the composites
    # built on it (procrustes/ops/_functional.py).
    generate_vmap_rule = True

    @staticmethod
    def forward(X, R, s, keep):
        return s[..., None, None] * (X @ R.mT)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(*inputs)
        ctx.save_for_forward(*inputs)

    @staticmethod
    def backward(ctx, g):
        X, R, s, keep = ctx.saved_tensors
        unused = ~keep & (g == 0).all(-1)
        X_used = masked(~unused, X)
        sg = s[..., None, None] * g
        return sg @ R, sg.mT @ X_used, (g * (X_used @ R.mT)).sum((-2, -1)), None

    @staticmethod
    def jvp(ctx, dX, dR, ds, _):
        # Forward mode has no cotangent to test: the plain derivative (a masked point's tangent
        # lives in its own output only).
        X, R, s, _ = ctx.saved_tensors
        out = torch.zeros_like(X)
        if dX is not None:
            out = out + s[..., None, None] * (dX @ R.mT)
        if dR is not None:
            out = out + s[..., None, None] * (X @ dR.mT)
        if ds is not None:
            out = out + ds[..., None, None] * (X @ R.mT)
        return out


def pose_outputs(X, c, R, s, keep=None):
    """aligned = s R x~ and t = -s R c, so that aligned = s R x + t. With ``keep`` (the points
    of non-zero weight), masked points are aligned from their given coordinates too, and their
    unused outputs reach no gradient (``_PoseWithMasks``)."""
    if keep is None:
        aligned = s[..., None, None] * (X @ R.mT)
    else:
        aligned = _PoseWithMasks.apply(X, R, s, keep)
    t = -s[..., None] * (R @ c[..., None])[..., 0]
    return aligned, t


def gpa_loop(
    S: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    tol: float = 1e-8,
    max_iter: int = 100,
    scale: bool = False,
    center: bool = True,
    init_mean: bool = False,
    n_iter: Optional[torch.Tensor] = None,
    polar: Callable[[torch.Tensor], torch.Tensor] = special_polar,
):
    """GPA of S (B, F, P, D), any D >= 2 (the op's kernel is D = 3). Returns (aligned, rotations,
    translations, scales, mean, n_iter, converged) like the op. With ``n_iter`` (B,) given, sequence b runs exactly n_iter[b]
    iterations whatever ``tol`` says (the unroll mode), and ``converged`` is all False.

    Zero weights are masks: such a point reaches no sum and receives no gradient (nor does its
    weight); only its own ``aligned`` is computed, from its given coordinates. The stopping test
    is relative to the data's size (``stopping_threshold``) and the iteration runs on the data
    times an exact power of two (``exact_unit``), both as in the kernel."""
    B, F, P, D = S.shape
    w, keep = zero_weight_masks(weights)
    w = torch.ones_like(S[..., 0]) if w is None else w
    c, X_given = centre_frames(S, w, center)
    down, up = exact_unit(S, keep)
    X = masked(keep, X_given * down[:, None, None, None])  # what the iteration sees: 0 where masked
    norm2 = (w * X.square().sum(-1)).sum(-1)
    W_point = w.sum(-2)
    seen = W_point > 0
    inv_W_point = _safe_reciprocal(W_point)
    finite = torch.isfinite(X.sum((-3, -2, -1)) + w.sum((-2, -1)) + norm2.sum(-1) + c.sum((-2, -1)))
    X = torch.where(finite[:, None, None, None], X, torch.zeros_like(X))  # keep NaN out of shared ops
    norm2 = torch.where(finite[:, None], norm2, torch.zeros_like(norm2))
    threshold = stopping_threshold(tol, norm2, w, D)
    if init_mean:
        M = (w[..., None] * X).sum(1) * inv_W_point[..., None]
    else:
        M = X[:, 0]  # 0 where frame 1 masks the point
    R = torch.eye(D, dtype=S.dtype, device=S.device).expand(B, F, D, D)
    s = torch.ones_like(norm2)
    count = torch.zeros(B, dtype=torch.long, device=S.device)
    converged = torch.zeros(B, dtype=torch.bool, device=S.device)
    active = finite.clone()
    n_seen = seen.sum(-1).clamp(min=1)
    for it in range(1, max_iter + 1):
        if n_iter is not None:
            active = finite & (n_iter >= it)
        if not bool(active.any()):
            break
        R_new, s_new = fit_frames(X, w, M, norm2, scale, polar)
        M_next = torch.einsum("bf,bfp,bfij,bfpj->bpi", s_new, w, R_new, X) * inv_W_point[..., None]
        M_next = torch.where(seen[..., None], M_next, M)
        change = (M_next - M).square().sum((-2, -1)) / (float(D) * n_seen)
        R = torch.where(active[:, None, None, None], R_new, R)
        s = torch.where(active[:, None], s_new, s)
        M = torch.where(active[:, None, None], M_next, M)
        count = count + active.long()
        if n_iter is None and tol > 0:
            newly = active & (change <= threshold)
            converged = converged | newly
            active = active & ~newly
    # a last fit against the final reference (as the kernel does; not counted in n_iter)
    R, s = fit_frames(X, w, M, norm2, scale, polar)
    Q = R[:, 0].mT  # gauge: frame 1 keeps its orientation
    R = Q[:, None] @ R
    M = (M @ Q.mT) * up[:, None, None]  # back in the data's units, exactly
    aligned, t = pose_outputs(X_given, c, R, s, keep)
    nan = ~finite
    outs = [aligned, R, t, s, M]
    outs = [torch.where(nan.reshape(-1, *([1] * (o.dim() - 1))), torch.full_like(o, float("nan")), o) for o in outs]
    count = torch.where(nan, torch.zeros_like(count), count)
    return (*outs, count, converged & finite)
