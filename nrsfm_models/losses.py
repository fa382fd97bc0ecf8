"""The paper's training loss: alpha * reprojection + beta * nuclear norm of the GPA-aligned
sequence (alpha = 9, beta = 0.1).

Documented choices (the paper leaves them open): the reprojection term is the mean over visible
points of the Euclidean 2-D error |w_p - (R_f S~_f)_p[:2]|; the nuclear norm is that of each
window's F x 3P matrix of aligned shapes, divided by F, averaged over the batch.
"""
from __future__ import annotations

import torch


def reprojection_error(W: torch.Tensor, mask: torch.Tensor, camera_shape: torch.Tensor) -> torch.Tensor:
    err = (W - camera_shape[..., :2]).norm(dim=-1)
    return (err * mask).sum() / mask.sum().clamp(min=1)


def nuclear_norm(aligned: torch.Tensor) -> torch.Tensor:
    B, F, P, _ = aligned.shape
    return torch.linalg.matrix_norm(aligned.reshape(B, F, 3 * P), ord="nuc").mean() / F


def nrsfm_loss(out: dict, W: torch.Tensor, mask: torch.Tensor, alpha: float = 9.0, beta: float = 0.1,
               use_nuclear: bool = True) -> dict:
    terms = {"reprojection": reprojection_error(W, mask, out["camera_shape"])}
    terms["loss"] = alpha * terms["reprojection"]
    if use_nuclear and "aligned" in out:
        terms["nuclear"] = nuclear_norm(out["aligned"])
        terms["loss"] = terms["loss"] + beta * terms["nuclear"]
    return terms
