r"""Weighted rigid (and similarity) alignment of corresponding point sets.

Convention, used everywhere in the library: points are rows, ``X, Y`` of shape (..., P, D)
(D = 3 and D = 2 run fused ops; any other D >= 2, procrustes.kabsch_nd), and the alignment of
X onto Y is

    aligned = s * X @ R^T + t        (point by point: s R x_p + t),

minimising ``sum_p w_p |s R x_p + t - y_p|^2``.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from . import ops  # noqa: F401  (defines the torch.ops.procrustes ops)
from .ops.kabsch import kabsch as _kabsch_op
from .ops.kabsch2d import kabsch2d as _kabsch2d_op
from .kabsch_nd import kabsch_nd
from ._validation import (broadcast_batch_shapes, check_floating_tensor, check_non_negative_weights,
                          check_same_device, check_weights_tensor, compute_dtypes, weights_as_values)


class KabschResult(NamedTuple):
    """Result of :func:`kabsch`: ``aligned = scale * X @ rotation^T + translation``."""

    rotation: torch.Tensor  # (..., D, D)
    translation: torch.Tensor  # (..., D)
    scale: torch.Tensor  # (...); ones unless scale=True

    def _points(self, fn, X, Y, weights):
        """X, Y (and weights) checked as :func:`kabsch` checks them and broadcast to the batch, in
        float64 (float32 on MPS), for the fit's own dimension D."""
        Xf, Yf, wf, batch, _ = _prepare(fn, X, Y, weights)
        P, D = Xf.shape[-2:]
        if D != self.rotation.shape[-1]:
            raise ValueError(f"{fn}: the points have dimension D={D} but the fit has D={self.rotation.shape[-1]}")
        wide = torch.float64 if Xf.device.type != "mps" else torch.float32
        X, Y = (t.reshape(*batch, P, D).to(wide) for t in (Xf, Yf))
        return X, Y, None if wf is None else wf.reshape(*batch, P).to(wide)

    def apply(self, X: torch.Tensor) -> torch.Tensor:
        """``scale * X @ rotation^T + translation`` for points X (..., P, D) as rows."""
        return self.scale[..., None, None] * (X.to(self.rotation.dtype) @ self.rotation.mT) + self.translation[..., None, :]

    def rmsd(self, X: torch.Tensor, Y: torch.Tensor, weights: Optional[torch.Tensor] = None) -> torch.Tensor:
        r"""The weighted root-mean-square deviation of the fit, ``sqrt(sum_p w_p |s R x_p + t -
        y_p|^2 / sum_p w_p)`` (...), for the X, Y (and weights) it was fitted to (any others
        are accepted too). Evaluated directly from the residuals in float64 (not from the
        moments, which cancel for a near-exact fit), differentiable; zero weights are masks (a
        NaN there does not reach it); 0 for an item with no weight. The rssd of scipy's
        ``align_vectors`` is ``rmsd * sqrt(sum_p w_p)``."""
        X, Y, w = self._points("KabschResult.rmsd", X, Y, weights)
        residual = self.apply(X) - Y
        if w is None:
            return residual.square().sum(-1).mean(-1).sqrt().to(self.rotation.dtype)
        keep = w != 0
        squared = torch.where(keep, residual.square().sum(-1), torch.zeros_like(w))
        total = (w * squared).sum(-1)
        W = w.sum(-1)
        mean_square = torch.where(W > 0, total / torch.where(W > 0, W, torch.ones_like(W)), torch.zeros_like(W))
        return mean_square.sqrt().to(self.rotation.dtype)

    def singular_values(self, X: torch.Tensor, Y: torch.Tensor, weights: Optional[torch.Tensor] = None, *,
                        signed: bool = False) -> torch.Tensor:
        r"""The singular values (..., D), descending, of the weighted covariance
        ``M = sum_p w_p (y_p - ybar)(x_p - xbar)^T`` that the fit maximised ``tr(R^T M)`` over
        (roma's ``return_singular_values``): how well determined the rotation is (it is
        unique when the two smallest det-corrected ones do not sum to zero). ``signed=True``
        gives the det-corrected ones, the last negated where the best rotation needs a
        reflection of the SVD's (then ``tr(R^T M)`` is their sum). Computed in float64 by
        LAPACK's ``svdvals`` (differentiable); zero weights are masks."""
        from .reference import weighted_moments  # the same moments as the fit

        X, Y, w = self._points("KabschResult.singular_values", X, Y, weights)
        M = weighted_moments(X, Y, w)[6]
        finite = torch.isfinite(M).flatten(-2).all(-1)
        M = torch.where(finite[..., None, None], M, torch.zeros_like(M))
        sigma = torch.linalg.svdvals(M)
        if signed:
            flip = torch.linalg.det(M) < 0
            sigma = torch.cat((sigma[..., :-1], torch.where(flip, -sigma[..., -1], sigma[..., -1])[..., None]), -1)
        sigma = torch.where(finite[..., None], sigma, torch.full_like(sigma, float("nan")))
        return sigma.to(self.rotation.dtype)


def _prepare(fn, X, Y, weights):
    check_floating_tensor(X, "X", fn)
    check_floating_tensor(Y, "Y", fn)
    for name, t in (("X", X), ("Y", Y)):
        if t.dim() < 2 or t.shape[-1] < 2:
            raise ValueError(f"{fn}: {name} must have shape (..., P, D) with D >= 2 (points as rows); "
                             f"got {tuple(t.shape)}")
    D = X.shape[-1]
    if Y.shape[-1] != D:
        raise ValueError(f"{fn}: X and Y must have the same dimension D; got X {tuple(X.shape)} and Y {tuple(Y.shape)}")
    P = X.shape[-2]
    if Y.shape[-2] != P:
        raise ValueError(
            f"{fn}: X and Y must have the same number of points P; got X {tuple(X.shape)} (P={P}) "
            f"and Y {tuple(Y.shape)} (P={Y.shape[-2]})"
        )
    if P < D:
        raise ValueError(f"{fn}: needs at least D={D} points per set to determine a rotation; got P={P}")
    shapes = {"X": X.shape[:-2], "Y": Y.shape[:-2]}
    if weights is not None:
        check_weights_tensor(weights, fn)
        if weights.dim() < 1 or weights.shape[-1] != P:
            raise ValueError(f"{fn}: weights must have shape (..., P) with P={P}; got {tuple(weights.shape)}")
        shapes["weights"] = weights.shape[:-1]
    check_same_device(fn, X=X, Y=Y, weights=weights)
    batch = broadcast_batch_shapes(fn, **shapes)
    compute, out = compute_dtypes(X, Y, weights)
    weights = weights_as_values(weights, X)

    def flat(t, tail):
        return t.to(compute).expand(*batch, *tail).reshape(-1, *tail)

    Xf, Yf = flat(X, (P, D)), flat(Y, (P, D))
    wf = None if weights is None else flat(weights, (P,))
    return Xf, Yf, wf, batch, out


def kabsch(
    X: torch.Tensor,
    Y: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    *,
    scale: bool = False,
    allow_reflection: bool = False,
) -> KabschResult:
    r"""Rotation R, translation t and scale s minimising ``sum_p w_p |s R x_p + t - y_p|^2``.

    The weighted Kabsch solution: with weighted centroids ``xbar, ybar`` and covariance
    ``M = sum_p w_p (y_p - ybar)(x_p - xbar)^T``, ``R = special_procrustes(M)``,
    ``s = tr(R^T M) / sum_p w_p |x_p - xbar|^2`` (Umeyama) when ``scale=True`` else 1, and
    ``t = ybar - s R xbar``.

    Args:
        X, Y: (..., P, D) corresponding points as rows, any D >= 2 and P >= D; batch dims
            broadcast. D = 3 and D = 2 run fused C++ ops (2-D in closed form,
            docs/kabsch2d.md); any other D the same math in torch (procrustes.kabsch_nd).
        weights: optional (..., P), non-negative, or a boolean mask (True = weight 1, False =
            weight 0). They enter the objective once (not
            squared). A zero weight is a mask: exactly the same as deleting the point, even
            where its coordinates are NaN or Inf, and the gradients of its coordinates and of
            the zero weight itself are exactly 0 (docs/api.md, "Zero weights are masks"). If
            every weight of an item is zero the problem is empty: R = I, t = 0, s = 1, zero
            gradients.
        scale: also fit a similarity scale (Umeyama). A collapsed X (all points equal) gives s = 1.
        allow_reflection: allow det(R) = -1.

    Returns:
        :class:`KabschResult` (rotation (..., D, D), translation (..., D), scale (...)).

    Raises ``TypeError`` for non-floating inputs and ``ValueError`` for wrong shapes, devices,
    negative weights or P < D. A NaN or Inf in one item (other than at a zero-weight point)
    makes that item's outputs NaN only.
    """
    fn = "kabsch"
    Xf, Yf, wf, batch, out = _prepare(fn, X, Y, weights)
    D = Xf.shape[-1]
    if D == 3:
        R, t, s, _ = _kabsch_op(Xf, Yf, wf, bool(scale), bool(allow_reflection))
    elif D == 2:
        R, t, s, _ = _kabsch2d_op(Xf, Yf, wf, bool(scale), bool(allow_reflection))
    else:
        check_non_negative_weights(wf, fn)
        R, t, s = kabsch_nd(Xf, Yf, wf, bool(scale), bool(allow_reflection))
    return KabschResult(R.reshape(*batch, D, D).to(out), t.reshape(*batch, D).to(out), s.reshape(batch).to(out))


def align_points(
    X: torch.Tensor,
    Y: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    *,
    scale: bool = False,
    allow_reflection: bool = False,
) -> torch.Tensor:
    """X aligned onto Y: ``s * X @ R^T + t`` with (R, t, s) from :func:`kabsch`; shape of the
    broadcast batch (..., P, D). Points of zero weight are aligned too, from their given
    coordinates (NaN where they are NaN), without influencing the pose."""
    R, t, s = kabsch(X, Y, weights, scale=scale, allow_reflection=allow_reflection)
    return s[..., None, None] * (X.to(R.dtype) @ R.mT) + t[..., None, :]
