"""The full network: per-frame predictor, context layer, and (in training) the GPA layer."""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

import procrustes

from .canonical import CanonicalizationNet
from .context import ContextLayer
from .onednn_linear import LINEAR_BACKENDS, route_linear_layers_through_onednn
from .predictor import C3DPOPredictor


# How the GPA layer groups the frames in training: each window on its own (the paper), or every
# frame of the batch together, so that the nuclear term sees one low-rank set (config.nuclear_over)
GPA_GROUPINGS = ("window", "batch")


class NRSfMNet(nn.Module):
    """``forward(W, mask)`` with W (B, F, P, 2) normalised windows and mask (B, F, P) returns a
    dict: ``shape`` S~ (B, F, P, 3) in each frame's canonical frame, ``rotation`` (B, F, 3, 3),
    ``camera_shape`` = S~ R^T (the reconstruction in the camera frame), and, when the GPA layer
    is on and the module is training, ``aligned`` = GPA(S~) with the mask as weights: per window
    (B, F, P, 3), or with ``gpa_over="batch"`` all B * F frames aligned together (1, B * F, P, 3),
    so that the nuclear term sees the batch as one low-rank set.
    ``canonical_rotations`` (B, F, n, 3, 3), optional, are the random rotations of the
    canonicalisation loss (drawn inside when not given). ``linear_backend`` "onednn" runs the
    float32 CPU products of every linear layer in oneDNN (onednn_linear.py)."""

    def __init__(self, n_points: int, *, n_basis: int = 10, use_context: bool = True, use_gpa: bool = True,
                 all_one_series: bool = False, gpa_backward: str = "one_step", width: int = 1024,
                 use_canonicalization: bool = False, linear_backend: str = "aten", gpa_over: str = "window"):
        super().__init__()
        self.predictor = C3DPOPredictor(n_points, n_basis, width)
        # C3DPO's psi, sharing the predictor's shape basis ("Ours Canonical" and the C3DPO baseline)
        self.canonicalization = (CanonicalizationNet(n_points, self.predictor.shape_basis, width=min(width, 256))
                                 if use_canonicalization else None)
        self.context = ContextLayer(n_points, all_one_series=all_one_series) if use_context else None
        self.gpa = procrustes.GPALayer(tol=1e-8, max_iter=100, backward=gpa_backward) if use_gpa else None
        self.gpa_backward = gpa_backward
        if gpa_over not in GPA_GROUPINGS:
            raise ValueError(f"NRSfMNet: gpa_over must be one of {GPA_GROUPINGS}; got {gpa_over!r}")
        self.gpa_over = gpa_over
        if linear_backend not in LINEAR_BACKENDS:
            raise ValueError(f"NRSfMNet: linear_backend must be one of {LINEAR_BACKENDS}; got {linear_backend!r}")
        if linear_backend == "onednn":
            route_linear_layers_through_onednn(self)

    def forward(self, W: torch.Tensor, mask: torch.Tensor, with_gpa: Optional[bool] = None,
                canonical_rotations: Optional[torch.Tensor] = None):
        B, F, P, _ = W.shape
        shape, R = self.predictor(W.reshape(B * F, P, 2), mask.reshape(B * F, P))
        shape, R = shape.view(B, F, P, 3), R.view(B, F, 3, 3)
        if self.context is not None:
            shape = self.context(shape)
        out = {"shape": shape, "rotation": R, "camera_shape": shape @ R.mT}
        use_gpa = (self.training if with_gpa is None else with_gpa) and self.gpa is not None
        if use_gpa:
            weights = mask if procrustes.gpa_modes.get_mode(self.gpa_backward).weights else None
            if self.gpa_over == "batch":
                out["aligned"] = self.gpa(shape.reshape(1, B * F, P, 3),
                                          None if weights is None else weights.reshape(1, B * F, P))
            else:
                out["aligned"] = self.gpa(shape, weights)
        if self.training and self.canonicalization is not None:
            out["canonicalization"] = self.canonicalization.loss(
                shape.reshape(B * F, P, 3),
                None if canonical_rotations is None else canonical_rotations.reshape(B * F, -1, 3, 3))
        return out
