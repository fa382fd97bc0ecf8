"""Each frame's depth magnitude taken from a whole-sequence factorisation (BMM), without
ground truth.

Under orthographic projection the observed x, y fix a frame's shape up to its depth, and the
model predicts that depth window by window. Where training settles on a slightly wrong camera
elevation, the depth comes out stretched or flattened by a nearly constant factor over the
whole sequence (docs/results.md, "The depth's magnitude": yoga, seed 0, 20-35 % too deep in
every part of it), while its sign stays right. Nothing in the reprojection error sees this,
and one window cannot.

BMM's cameras come from one corrective matrix fitted to the whole sequence under the
orthonormality of every camera, so on a sequence seen over a wide camera arc the magnitude of
its depth relative to x, y is fixed by the whole sequence at once; on the Akhter sequences
other than dance it matches the truth's to 2-3 %. Its shapes, though, come from a
nuclear-norm step, which shrinks what the tracks do not pin down: where they leave the depth
open BMM's comes out flatter than the truth (0.6-0.9 of it on dance, the development takes
and the tests' synthetic body). The rules (``DEPTH_SPREAD_RULES``), each keeping the model's depth up to a factor about
each frame's mean depth:

- ``"sequence"``: one factor for the whole sequence, the ratio of the norms of BMM's and the
  model's centred depths over all frames together;
- ``"frame"``: a factor per frame, the ratio of the two in that frame, kept within
  ``FRAME_LIMITS`` so a frame whose BMM depth is nearly flat cannot flatten the model's;
- ``"none"``: the model's own depth.

Spreads are the norms of the centred depth over the points BMM was compared on
(reference_signs.ReferenceSigns ``compared``), in the tracks' units. Which rule the evaluation
uses was chosen on the development runs (protocol.depth_spread_rules), where a rule must also
leave an exact reconstruction exact; the BMM rules fail that because of the shrinkage, so the
default is ``"none"`` and the others are there to opt into (``--depth-spread``).
"""
from __future__ import annotations

import torch

from .stitching import centred_depth

DEPTH_SPREAD_RULES = ("sequence", "frame", "none")
FRAME_LIMITS = (0.5, 2.0)


def spread_factors(model_spread: torch.Tensor, reference_spread: torch.Tensor, rule: str) -> torch.Tensor:
    """(F,) the factor each frame's centred depth is multiplied by under ``rule``, from the
    model's and the reference's per-frame depth spreads (F,) in the same units. A frame where
    either spread is zero or not finite gets the sequence's factor under ``"sequence"`` and 1
    under ``"frame"``; a sequence with no usable frame, or whose factor is not finite, gets 1."""
    if rule not in DEPTH_SPREAD_RULES:
        raise ValueError(f"spread_factors: rule must be one of {', '.join(DEPTH_SPREAD_RULES)}; got {rule!r}")
    model_spread, reference_spread = torch.as_tensor(model_spread).double(), torch.as_tensor(reference_spread).double()
    if model_spread.shape != reference_spread.shape or model_spread.ndim != 1:
        raise ValueError(f"spread_factors: model_spread and reference_spread must both have shape (F,); got "
                         f"{tuple(model_spread.shape)} and {tuple(reference_spread.shape)}")
    ones = torch.ones_like(model_spread)
    usable = torch.isfinite(model_spread) & torch.isfinite(reference_spread) & (model_spread > 0) & (reference_spread > 0)
    if rule == "none" or not bool(usable.any()):
        return ones
    if rule == "sequence":
        factor = _norm(reference_spread[usable]) / _norm(model_spread[usable])
        return ones * factor if torch.isfinite(factor) else ones
    ratio = torch.where(usable, reference_spread / torch.where(usable, model_spread, 1.0), 1.0)
    return ratio.clamp(*FRAME_LIMITS)


def _norm(x: torch.Tensor) -> torch.Tensor:
    """The 2-norm of positive ``x`` without underflow or overflow in the squares."""
    top = x.max()
    return top * (x / top).norm()


def rescaled_depth(camera_shape: torch.Tensor, mask: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """``camera_shape`` (F, P, 3) with each frame's depth scaled by ``factors`` (F,) about its
    mean depth over the visible points (``mask`` (F, P)); x and y unchanged."""
    if camera_shape.ndim != 3 or camera_shape.shape[-1] != 3:
        raise ValueError(f"rescaled_depth: camera_shape must have shape (F, P, 3); got {tuple(camera_shape.shape)}")
    F, P = camera_shape.shape[:2]
    if tuple(mask.shape) != (F, P) or tuple(factors.shape) != (F,):
        raise ValueError(f"rescaled_depth: mask must have shape (F, P) = ({F}, {P}) and factors (F,) = ({F},); got "
                         f"{tuple(mask.shape)} and {tuple(factors.shape)}")
    z = camera_shape[..., 2]
    m = mask.to(z.dtype)
    mean = torch.where(m > 0, z, 0.0).sum(-1, keepdim=True) / m.sum(-1, keepdim=True).clamp_min(1.0)
    depth = mean + factors.to(z.dtype)[:, None] * (z - mean)
    return torch.cat([camera_shape[..., :2], depth[..., None]], -1)


def depth_norms(camera_shape: torch.Tensor, compared: torch.Tensor) -> torch.Tensor:
    """(F,) the norm of each frame's centred depth over its ``compared`` points (F, P); what the
    other points hold, NaN included, does not matter."""
    return centred_depth(torch.where(compared[..., None], camera_shape.double(), 0.0), compared).norm(dim=-1)
