"""The paper's training loss: alpha * reprojection + beta * nuclear norm of the GPA-aligned
sequence (alpha = 9, beta = 0.1).

Documented choices (the paper leaves them open): the reprojection term is the mean over the
visible points of each window of the Euclidean 2-D error |w_p - (R_f S~_f)_p[:2]|, averaged over
windows; the nuclear norm is that of each window's F x 3P matrix of aligned shapes, divided by F
(or, optionally, by its Frobenius norm), averaged over the batch.
"""
from __future__ import annotations

import torch

import procrustes


def reprojection_error(W: torch.Tensor, mask: torch.Tensor, camera_shape: torch.Tensor) -> torch.Tensor:
    """Mean over each window's visible points, then over windows: a mean of per-window terms,
    so that a batch split over processes averages back to the same loss and gradient."""
    err = (W - camera_shape[..., :2]).norm(dim=-1)
    return ((err * mask).sum((-2, -1)) / mask.sum((-2, -1)).clamp(min=1)).mean()


def nuclear_norm(aligned: torch.Tensor, scale_free: bool = False) -> torch.Tensor:
    """|S^|_* / F per window, averaged. ``scale_free`` divides by |S^|_F instead: the nuclear
    norm also measures size, and with the 2-D extent pinned by the reprojection term its
    cheapest descent is to shrink depth (a flattening bias); |X|_* / |X|_F in [1, sqrt(rank)]
    only measures how far from rank 1 the aligned sequence is."""
    B, F, P, _ = aligned.shape
    X = aligned.reshape(B, F, 3 * P)
    nuclear = torch.linalg.matrix_norm(X, ord="nuc")
    if scale_free:
        return (nuclear / torch.linalg.matrix_norm(X).clamp(min=1e-12)).mean()
    return nuclear.mean() / F


def mean_shape_loss(shape: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The paper's "Ours Mean" loss as printed: sum_i |(tr R^_i - 1) / 2| with R^_i the rotation of
    frame i onto the plain mean shape of its window (Kabsch), averaged over windows. As printed it
    drives |cos theta_i| to 0; its intended sign is ambiguous (reference notes)."""
    mean = ((shape * mask[..., None]).sum(1) / mask.sum(1)[..., None].clamp(min=1))[:, None].expand_as(shape)
    R = procrustes.kabsch(shape, mean, mask).rotation
    return ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).abs().sum(-1).mean()


def depth_roughness(camera_shape: torch.Tensor) -> torch.Tensor:
    """How far each window's depth moves between consecutive frames, relative to its size:
    mean_f,p (z_f+1,p - z_f,p)^2 / mean_f,p z_f,p^2 (depth centred per frame, because an
    orthographic camera leaves each frame's depth offset open), averaged over windows.

    Why: x, y are the tracks', so what a frame can get wrong on its own is its depth, for
    instance a mirrored frame (z -> -z), which costs about 8 / (F - 1) here and nothing in the
    reprojection term; smooth motion (a camera turning theta per frame) costs about theta^2.
    Divided by the depth's size so that, like the scale-free nuclear term, it cannot be
    lowered by flattening the shapes. Off in the defaults: on the development takes it made
    the depth worse (docs/results.md, "A temporal term in the loss")."""
    z = camera_shape[..., 2]
    z = z - z.mean(-1, keepdim=True)
    if z.shape[-2] < 2:
        return z.new_zeros(())
    # The ratio does not change when a window's depth is scaled, nor does its gradient when the
    # scale is held constant; dividing by the largest |z| first keeps the squares inside float32
    # (at 1e-20 they underflowed to a roughness of 0, at 1e25 they overflowed to NaN).
    z = z / z.abs().amax((-2, -1), keepdim=True).clamp(min=torch.finfo(z.dtype).tiny).detach()
    motion = (z[..., 1:, :] - z[..., :-1, :]).pow(2).mean((-2, -1))
    return (motion / z.pow(2).mean((-2, -1)).clamp(min=1e-12)).mean()


def nrsfm_loss(out: dict, W: torch.Tensor, mask: torch.Tensor, alpha: float = 9.0, beta: float = 0.1,
               use_nuclear: bool = True, mean_loss_weight: float = 0.0, nuclear_scale_free: bool = False,
               temporal_weight: float = 0.0) -> dict:
    """alpha * reprojection + beta * nuclear norm (of the GPA-aligned shapes when the GPA layer
    ran, else of the unaligned ones, as in the paper's "w/o GPA" row) [+ the mean-shape loss]
    [+ temporal_weight * the depth's roughness over each window's frames]."""
    terms = {"reprojection": reprojection_error(W, mask, out["camera_shape"])}
    terms["loss"] = alpha * terms["reprojection"]
    if use_nuclear:
        terms["nuclear"] = nuclear_norm(out["aligned"] if "aligned" in out else out["shape"], nuclear_scale_free)
        terms["loss"] = terms["loss"] + beta * terms["nuclear"]
    if mean_loss_weight:
        terms["mean_shape"] = mean_shape_loss(out["shape"], mask)
        terms["loss"] = terms["loss"] + mean_loss_weight * terms["mean_shape"]
    if temporal_weight:
        terms["temporal"] = depth_roughness(out["camera_shape"])
        terms["loss"] = terms["loss"] + temporal_weight * terms["temporal"]
    if "canonicalization" in out:  # C3DPO weighs it 1, like the reprojection term
        terms["canonicalization"] = out["canonicalization"]
        terms["loss"] = terms["loss"] + terms["canonicalization"]
    return terms
