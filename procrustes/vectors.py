r"""The rotation that best aligns corresponding direction vectors (Wahba's problem).

Same convention as :func:`procrustes.kabsch`: vectors are rows, ``a, b`` of shape (..., P, D),
and the rotation maps the FIRST argument onto the SECOND, ``R a_p ~ b_p``. Unlike kabsch there
is no centring and no translation: the vectors are directions (or any vectors attached to the
origin), and a single pair is already a well-posed (if non-unique) problem. The math is in
docs/rotations.md.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from ._validation import (broadcast_batch_shapes, check_floating_tensor, check_same_device, check_weights_tensor,
                          compute_dtypes, weights_as_values)
from .polar import special_procrustes

MIN_VECTORS = 1


class VectorAlignment(NamedTuple):
    """Result of :func:`align_vectors`: ``b_p ~ rotation @ a_p``."""

    rotation: torch.Tensor  # (..., D, D)
    rssd: torch.Tensor  # (...): sqrt(sum_p w_p |R a_p - b_p|^2), the primary pair left out


def _prepare(fn, a, b, weights):
    check_floating_tensor(a, "a", fn)
    check_floating_tensor(b, "b", fn)
    for name, t in (("a", a), ("b", b)):
        if t.dim() < 2:
            raise ValueError(
                f"{fn}: {name} must have shape (..., P, D) (vectors as rows; a single vector is "
                f"(1, D), e.g. {name}[None]); got {tuple(t.shape)}"
            )
    P, D = a.shape[-2:]
    if tuple(b.shape[-2:]) != (P, D):
        raise ValueError(
            f"{fn}: a and b must have the same number of vectors P and dimension D; got a "
            f"{tuple(a.shape)} (P={P}, D={D}) and b {tuple(b.shape)} (P={b.shape[-2]}, D={b.shape[-1]})"
        )
    if P < MIN_VECTORS:
        raise ValueError(f"{fn}: needs at least {MIN_VECTORS} vector pair per item; got P={P}")
    shapes = {"a": a.shape[:-2], "b": b.shape[:-2]}
    if weights is not None:
        check_weights_tensor(weights, fn)
        weights = weights_as_values(weights, a)
        if weights.dim() < 1 or weights.shape[-1] != P:
            raise ValueError(f"{fn}: weights must have shape (..., P) with P={P}; got {tuple(weights.shape)}")
        shapes["weights"] = weights.shape[:-1]
    check_same_device(fn, a=a, b=b, weights=weights)
    batch = broadcast_batch_shapes(fn, **shapes)
    compute, out = compute_dtypes(a, b, weights)
    a = a.to(compute).expand(*batch, P, D)
    b = b.to(compute).expand(*batch, P, D)
    if weights is not None:
        weights = weights.to(compute).expand(*batch, P)
    return a, b, weights, out


def _safe_sqrt(x):
    """sqrt(x) for x >= 0 with derivative 0 (not inf) at 0: rssd = 0 is a minimum of a norm,
    where 0 is a valid subgradient, and every first and second derivative stays finite. NaN
    stays NaN (``0 * x``), so a poisoned item is not reported as perfectly aligned."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), 0.0 * x)


def _primary_matrix(M, a, b, primary):
    """For the items with a primary pair (``primary`` (..., P) has exactly one True there),
    the matrix whose special polar factor is the rotation constrained to map the primary
    direction n_a onto n_b exactly and best aligning the other pairs about that axis:

        M' = P_b M P_a + lam n_b n_a^T,   P_n = I - n n^T,   lam = 2 |M|_F (1 where M = 0).

    Its SVD splits into the pair (n_b, n_a) with singular value lam, larger than every singular
    value of the projected block, and that block's SVD; so the determinant correction of
    special_procrustes lands in the block and R n_a = n_b (docs/rotations.md, section 2). R does
    not depend on lam (any lam above the block's singular values gives the same R), so lam is
    detached. Items without a primary pair keep M; their dummy primary is never used.
    """
    has = primary.any(-1)
    idx = primary.to(torch.uint8).argmax(-1)  # the primary pair's index (0 where there is none)
    gather = idx[..., None, None].expand(*idx.shape, 1, a.shape[-1])
    a0 = torch.gather(a, -2, gather)[..., 0, :]
    b0 = torch.gather(b, -2, gather)[..., 0, :]
    dummy = torch.zeros_like(a0)
    dummy[..., 0] = 1.0
    a0 = torch.where(has[..., None], a0, dummy)  # selected before any arithmetic: no NaN leaks
    b0 = torch.where(has[..., None], b0, dummy)
    n_a = a0 / torch.linalg.vector_norm(a0, dim=-1, keepdim=True)
    n_b = b0 / torch.linalg.vector_norm(b0, dim=-1, keepdim=True)
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    P_a = eye - n_a[..., :, None] * n_a[..., None, :]
    P_b = eye - n_b[..., :, None] * n_b[..., None, :]
    size = torch.linalg.matrix_norm(M.detach())
    lam = torch.where(size > 0, 2.0 * size, torch.ones_like(size))
    M_primary = P_b @ M @ P_a + lam[..., None, None] * n_b[..., :, None] * n_a[..., None, :]
    return torch.where(has[..., None, None], M_primary, M)


def align_vectors(
    a: torch.Tensor,
    b: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    *,
    allow_reflection: bool = False,
) -> VectorAlignment:
    r"""Rotation R minimising ``sum_p w_p |R a_p - b_p|^2``: ``a`` rotated onto ``b``.

    The weighted Wahba problem, solved as ``R = special_procrustes(M)`` with
    ``M = sum_p w_p b_p a_p^T`` (no centring, no translation). Vector lengths act as implicit
    weights; normalise the vectors first if every direction should count equally.

    Conventions (docs/rotations.md has the table):

    * like :func:`kabsch`, R maps the first argument onto the second: ``b_p ~ R a_p``;
    * ``scipy.spatial.transform.Rotation.align_vectors(a, b)`` maps its *second* argument onto
      its first, so ``align_vectors(a, b).rotation`` equals
      ``Rotation.align_vectors(b, a)[0].as_matrix()`` (and the transpose of
      ``Rotation.align_vectors(a, b)[0].as_matrix()``), with the same rssd;
    * ``roma.rigid_vectors_registration(a, b, weights)`` has our argument order and returns the
      same matrix.

    Uniqueness: R is unique when ``sigma_i + sigma'_j > 0`` for every pair of the
    determinant-corrected singular values of M. In 3-D that holds for two or more
    non-parallel pairs in general position. With one pair, or all pairs parallel, every
    rotation that maps the direction of a onto that of b and then turns about b is optimal;
    the returned R is one of them (the one :func:`special_procrustes` gives: finite and
    deterministic, but not necessarily the shortest arc that scipy returns). It still aligns
    the given directions exactly, ``R a / |a| = b / |b|``, and its gradient is finite (damped
    where it is undetermined, docs/derivations.md, section 2).

    Args:
        a, b: (..., P, D) vectors as rows, P >= 1; batch dims broadcast. D = 3, or any D that
            :func:`special_procrustes` supports.
        weights: optional (..., P), non-negative, entering the objective once (not squared),
            or a boolean mask (True = 1, False = 0).
            A zero weight is a mask: the pair counts exactly as if deleted, even where its
            vectors hold NaN or Inf, and the gradients of its vectors and of the zero weight
            itself are exactly 0. All weights zero gives R = I and rssd = 0.
            One weight per item may be ``+inf`` (scipy's primary vector): that pair's
            directions are aligned exactly, ``R a_k / |a_k| = b_k / |b_k|``, and the other pairs
            fix the rotation about that axis by the same least squares; the primary pair's
            vectors must be nonzero, and it does not enter rssd (its lengths may differ). Its
            weight gets gradient 0. Items without an infinite weight are unaffected.
        allow_reflection: return the best orthogonal matrix (det may be -1).

    Returns:
        :class:`VectorAlignment` ``(rotation (..., D, D), rssd (...))`` with
        ``rssd = sqrt(sum_p w_p |R a_p - b_p|^2)`` over the finite-weight pairs, as scipy's
        rssd; its derivative at rssd = 0 is taken as 0 (finite everywhere).

    Raises ``TypeError`` for non-floating inputs and ``ValueError`` for wrong shapes, devices,
    P < 1, a negative weight, more than one infinite weight in an item, or a zero primary
    vector. A NaN or Inf in one item (other than at a zero-weight pair) makes that item's
    outputs NaN only. The weight checks read the weights' values, so with weights this
    function synchronises with the device and is not ``torch.func.vmap``-able; without
    weights it has no data-dependent control flow.
    """
    fn = "align_vectors"
    a, b, weights, out = _prepare(fn, a, b, weights)
    primary = None
    if weights is None:
        a_m, b_m = a, b
        M = b.mT @ a
    else:
        if bool((weights < 0).any()):
            raise ValueError(f"{fn}: weights must be non-negative (0 masks a pair, +inf marks a primary pair); "
                             "got a negative weight")
        primary = torch.isposinf(weights)
        if bool((primary.sum(-1) > 1).any()):
            raise ValueError(f"{fn}: at most one weight per item may be infinite (the primary pair); "
                             "got an item with several")
        if not bool(primary.any()):
            primary = None
        keep = weights != 0
        if primary is not None:
            keep = keep & ~primary
            lengths = torch.stack((torch.linalg.vector_norm(a, dim=-1), torch.linalg.vector_norm(b, dim=-1)))
            if bool((primary & (lengths == 0).any(0)).any()):
                raise ValueError(f"{fn}: a primary pair (infinite weight) must have nonzero vectors a and b; "
                                 "got a zero vector")
        # Masked (and primary) pairs are replaced by 0 before any arithmetic, and their weights
        # by a 0 with no gradient: nothing of them reaches the sums, not even a NaN.
        w = torch.where(keep, weights, torch.zeros_like(weights))
        a_m = torch.where(keep[..., None], a, torch.zeros_like(a))
        b_m = torch.where(keep[..., None], b, torch.zeros_like(b))
        M = (w[..., :, None] * b_m).mT @ a_m
        if primary is not None:
            M = _primary_matrix(M, a, b, primary)
    R = special_procrustes(M, allow_reflection=allow_reflection)
    residual = (a_m @ R.mT - b_m).square().sum(-1)
    if weights is not None:
        residual = w * residual
    rssd = _safe_sqrt(residual.sum(-1))
    return VectorAlignment(R.to(out), rssd.to(out))
