"""The ``one_step`` backward of GPA: one differentiable Procrustes step of every frame against
the detached converged reference (the paper's one-step gradient; docs/gpa.md).

Only the reference is detached: centring, rotations, scales and weights are differentiated.
The step runs on one of three code paths, picked by the options (same math on each):

* ``center=True, scale=False`` with 2-D or 3-D points (3-D is the paper's setting): the fused
  ``gpa_step`` op (C++ forward and backward; the 2-D rotation in closed form);
* ``center=True, scale=True`` with 2-D or 3-D points: the fused Kabsch op of that dimension
  (``kabsch`` or ``kabsch2d``), plus Gower's rescaling in torch;
* ``center=False``, or points of any other dimension: torch ops and the differentiable polar
  factor (the op for D = 3, procrustes.polar_nd otherwise).

Zero weights are masks on every path (docs/api.md): see ``procrustes.reference_gpa``.
"""
from __future__ import annotations

import torch

from . import reference_gpa
from .reference import masked, zero_weight_masks
from .kabsch import kabsch
from .ops.gpa_step import gpa_step


def _fused_step(S, w, mean):
    aligned, R, t, _ = gpa_step(S, w, mean)  # fused C++ step and backward, every autodiff mode
    return aligned, R, t, torch.ones_like(t[..., 0])


def _kabsch_step(S, w, mean, scale: bool):
    # With centred frames, sum_p w_ip m_p x~_ip^T is exactly the weighted Kabsch covariance
    # of frame i onto the mean, so the fused Kabsch op (C++ forward and backward) does the step.
    weights, keep = zero_weight_masks(w)
    weights = torch.ones_like(S[..., 0]) if weights is None else weights
    c, X = reference_gpa.centre_frames(S, weights, True)
    R, _, s = kabsch(S, mean[:, None].expand_as(S), w, scale=scale)  # the kabsch op masks by itself
    if scale:
        norm2 = (weights * masked(keep, X).square().sum(-1)).sum(-1)
        s = reference_gpa.gower_rescale(s, norm2)
    aligned, t = reference_gpa.pose_outputs(X, c, R, s, keep)
    return aligned, R, t, s


def _torch_step(S, w, mean, scale: bool, center: bool):
    weights, keep = zero_weight_masks(w)
    weights = torch.ones_like(S[..., 0]) if weights is None else weights
    c, X = reference_gpa.centre_frames(S, weights, center)
    X_weighted = masked(keep, X)
    norm2 = (weights * X_weighted.square().sum(-1)).sum(-1)
    R, s = reference_gpa.fit_frames(X_weighted, weights, mean, norm2, scale, reference_gpa.special_polar)
    aligned, t = reference_gpa.pose_outputs(X, c, R, s, keep)
    return aligned, R, t, s


def one_step(S, w, fixed_point, options):
    """(aligned, R, t, s, mean, n_iter, converged): one step against ``fixed_point``'s detached mean."""
    mean = fixed_point[4].detach()
    D = S.shape[-1]
    if not options.center or D not in (2, 3):
        step = _torch_step(S, w, mean, options.scale, options.center)
    elif options.scale:
        step = _kabsch_step(S, w, mean, options.scale)
    else:
        step = _fused_step(S, w, mean)
    return (*step, mean, fixed_point[5], fixed_point[6])
