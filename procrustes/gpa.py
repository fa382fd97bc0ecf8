r"""Generalized Procrustes Analysis (GPA) of point-set sequences, as a differentiable layer.

For a sequence of F frames of P corresponding points, GPA finds per-frame rotations (and
optionally scales) that align all frames to their common mean shape; the paper's "GPA layer"
(Deng et al., AAAI 2025). The whole iteration runs in one fused C++ call; gradients come from
one of three backward modes. Algorithm, gauge and derivations: docs/gpa.md.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import nn

from . import ops  # noqa: F401  (defines the torch.ops.procrustes ops)
from . import gpa_implicit, prn, reference_gpa
from .kabsch import kabsch
from ._validation import broadcast_batch_shapes, check_floating_tensor, check_same_device, compute_dtypes

BACKWARD_MODES = ("one_step", "unroll", "implicit", "prn", "prn_vjp")
PRN_MODES = ("prn", "prn_vjp")
REFERENCES = ("first", "mean")


class GPAResult(NamedTuple):
    """Result of :func:`gpa`. ``aligned[..., i, p, :] = scales[..., i] * rotations[..., i] @
    S[..., i, p, :] + translations[..., i]``."""

    aligned: torch.Tensor  # (..., F, P, 3)
    rotations: torch.Tensor  # (..., F, 3, 3); rotations[..., 0, :, :] = I (the gauge)
    translations: torch.Tensor  # (..., F, 3)
    scales: torch.Tensor  # (..., F); ones unless scale=True
    mean: torch.Tensor  # (..., P, 3), the converged reference shape
    n_iter: torch.Tensor  # (...) int64, iterations run
    converged: torch.Tensor  # (...) bool; False if max_iter was reached or the input is not finite


def _validate(S, weights, tol, max_iter, reference, backward, scale, center=True):
    fn = "gpa"
    check_floating_tensor(S, "S", fn)
    if S.dim() < 3 or S.shape[-1] != 3:
        raise ValueError(f"{fn}: S must have shape (..., F, P, 3) (frames of points as rows); got {tuple(S.shape)}")
    F, P = S.shape[-3], S.shape[-2]
    if F < 1 or P < 3:
        raise ValueError(f"{fn}: S needs F >= 1 frames of P >= 3 points; got F={F}, P={P}")
    shapes = {"S": S.shape[:-3]}
    if weights is not None:
        check_floating_tensor(weights, "weights", fn)
        if weights.dim() < 2 or tuple(weights.shape[-2:]) != (F, P):
            raise ValueError(f"{fn}: weights must have shape (..., F, P) = (..., {F}, {P}); got {tuple(weights.shape)}")
        shapes["weights"] = weights.shape[:-2]
        check_same_device(fn, S=S, weights=weights)
    if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
        raise ValueError(f"{fn}: max_iter must be an int >= 1; got {max_iter!r}")
    if not isinstance(tol, (int, float)) or not tol >= 0:
        raise ValueError(f"{fn}: tol must be a non-negative number; got {tol!r}")
    if reference not in REFERENCES:
        raise ValueError(f"{fn}: reference must be one of {REFERENCES}; got {reference!r}")
    if backward not in BACKWARD_MODES:
        raise ValueError(f"{fn}: backward must be one of {BACKWARD_MODES}; got {backward!r}")
    if backward == "implicit" and scale:
        raise ValueError(f"{fn}: backward='implicit' supports scale=False only")
    if backward in PRN_MODES and (scale or weights is not None):
        raise ValueError(f"{fn}: backward={backward!r} (PRN) supports neither weights nor scale=True")
    if backward in PRN_MODES and not center:
        raise ValueError(f"{fn}: backward={backward!r} (PRN) needs center=True")
    return broadcast_batch_shapes(fn, **shapes)


def _one_step(S, w, fixed_point, scale: bool, center: bool):
    """One differentiable Procrustes step of every frame against the detached converged
    reference: the paper's one-step gradient. Only the reference is detached."""
    mean = fixed_point[4].detach()
    if center and not scale:
        aligned, R, t, _ = torch.ops.procrustes.gpa_step(S, w, mean)  # fused C++ step and backward
        return aligned, R, t, torch.ones_like(t[..., 0]), mean, fixed_point[5], fixed_point[6]
    weights = torch.ones_like(S[..., 0]) if w is None else w
    c, X = reference_gpa.centre_frames(S, weights, center)
    norm2 = (weights * X.square().sum(-1)).sum(-1)
    if center:
        # With centred frames, sum_p w_ip m_p x~_ip^T is exactly the weighted Kabsch covariance
        # of frame i onto the mean, so the fused kabsch op (C++ forward and backward) does the step.
        R, _, s = kabsch(S, mean[:, None].expand_as(S), w, scale=scale)
        s = reference_gpa.gower_rescale(s, norm2) if scale else s
    else:
        R, s = reference_gpa.fit_frames(X, weights, mean, norm2, scale, reference_gpa.special_polar)
    aligned, t = reference_gpa.pose_outputs(X, c, R, s)
    return aligned, R, t, s, mean, fixed_point[5], fixed_point[6]


def gpa(
    S: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    *,
    tol: float = 1e-8,
    max_iter: int = 100,
    scale: bool = False,
    center: bool = True,
    reference: str = "first",
    backward: str = "one_step",
) -> GPAResult:
    r"""Aligns every frame of each sequence to the sequence's mean shape.

    Args:
        S: (..., F, P, 3) sequences of F frames of P points (rows); any leading batch dims.
        weights: optional (..., F, P), non-negative; 0 marks a point absent from a frame.
        tol: stop when the mean squared change of the reference (per coordinate, over points
            present in some frame, in squared data units) falls below ``tol``.
        max_iter: iteration cap; a sequence that reaches it has ``converged = False``.
        scale: also fit per-frame scales (with Gower's constraint that the scaled frames keep
            the inputs' total sum of squares).
        center: centre each frame on its weighted centroid first (translations are then
            returned); with False, rotations are about the origin.
        reference: initial reference, ``"first"`` (frame 1, as PRN) or ``"mean"`` (plain mean).
        backward: ``"one_step"`` (one differentiable step against the detached converged
            reference; cheap, the paper's choice), ``"unroll"`` (exact gradient of the
            iterations as executed; memory grows with n_iter) or ``"implicit"`` (exact gradient
            of the converged fixed point by the implicit function theorem; scale=False only),
            ``"prn"`` (PRN's published dense-Jacobian gradient) or ``"prn_vjp"`` (the same
            derivative without the Jacobian); the PRN modes differentiate ``aligned`` only and
            support neither weights nor scale (docs/prn.md).

    Returns:
        :class:`GPAResult`. Gauge: the free global rotation is fixed by ``rotations[..., 0] = I``
        (frame 1 is never rotated). A non-finite sequence gives NaN outputs and
        ``converged = False`` without touching the others.
    """
    batch = _validate(S, weights, tol, max_iter, reference, backward, scale, center)
    F, P = S.shape[-3], S.shape[-2]
    compute, out_dtype = compute_dtypes(S, weights)
    Sf = S.to(compute).expand(*batch, F, P, 3).reshape(-1, F, P, 3)
    wf = None if weights is None else weights.to(compute).expand(*batch, F, P).reshape(-1, F, P)
    init_mean = reference == "mean"
    args = (float(tol), int(max_iter), bool(scale), bool(center), init_mean)
    needs_grad = torch.is_grad_enabled() and (S.requires_grad or (weights is not None and weights.requires_grad))
    if backward == "implicit" and needs_grad:
        outs = gpa_implicit.gpa_implicit(Sf, wf, *args)
    elif backward in PRN_MODES and needs_grad:
        outs = prn.gpa_prn(Sf, float(tol), int(max_iter), init_mean, dense=backward == "prn")
    else:
        with torch.no_grad():
            fixed_point = torch.ops.procrustes.gpa(Sf.detach(), None if wf is None else wf.detach(), *args)
        if not needs_grad:
            outs = fixed_point
        elif backward == "one_step":
            outs = _one_step(Sf, wf, fixed_point, scale, center)
        else:  # unroll: autograd through the same iterations, re-run in torch
            loop = reference_gpa.gpa_loop(Sf, wf, float(tol), int(max_iter), scale, center, init_mean,
                                          n_iter=fixed_point[5])
            outs = (*loop[:5], fixed_point[5], fixed_point[6])
    aligned, R, t, s, mean, n_iter, converged = outs
    return GPAResult(
        aligned.reshape(*batch, F, P, 3).to(out_dtype),
        R.reshape(*batch, F, 3, 3).to(out_dtype),
        t.reshape(*batch, F, 3).to(out_dtype),
        s.reshape(*batch, F).to(out_dtype),
        mean.reshape(*batch, P, 3).to(out_dtype),
        n_iter.reshape(batch),
        converged.reshape(batch),
    )


class GPALayer(nn.Module):
    """Parameter-free GPA layer: ``forward(S, weights=None)`` returns the aligned shapes
    (..., F, P, 3); :meth:`result` returns the full :class:`GPAResult`. Options as :func:`gpa`."""

    def __init__(self, *, tol: float = 1e-8, max_iter: int = 100, scale: bool = False, center: bool = True,
                 reference: str = "first", backward: str = "one_step"):
        super().__init__()
        self.options = dict(tol=tol, max_iter=max_iter, scale=scale, center=center, reference=reference,
                            backward=backward)
        _validate(torch.zeros(1, 3, 3), None, tol, max_iter, reference, backward, scale, center)

    def result(self, S: torch.Tensor, weights: Optional[torch.Tensor] = None) -> GPAResult:
        return gpa(S, weights, **self.options)

    def forward(self, S: torch.Tensor, weights: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.result(S, weights).aligned

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())
