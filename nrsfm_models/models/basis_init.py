"""Starting the predictor's shape basis from BMM's reconstruction of the training tracks.

The predictor's last layer is the shape model: weight = basis (3P x K), bias = mean shape. By
default both start near zero, so the network begins with flat shapes and must find depth and
its sign from the loss alone. ``basis_init="bmm"`` (config) starts them instead from the
classical answer on the same 2-D tracks, without ground truth:

1. BMM (baselines/bmm.py) on each training sequence, over its frames with every point
   observed: S_f (P x 3) in the camera frame.
2. Each sequence's shapes divided by the RMS of its centred 2-D points: the windows' units
   (data/windows.py divides each window by that RMS over the window).
3. GPA (procrustes.gpa, rotations only) over all frames of all sequences, so the shapes share
   one frame: X_f = R_f S_f, mean M. Each sequence after the first is first given the depth
   reflection under which its mean matches the first one's (BMM leaves one open per sequence).
4. The mean goes into the bias, and the K leading principal directions of X_f - M, each times
   its standard deviation over the frames, into the basis columns: a coefficient of 1 is one
   standard deviation of BMM's deformation along that direction.

BMM's global depth reflection stays undetermined (orthographic); the mean fixes one chirality
for every frame, which is the point: a frame can no longer flip its depth sign alone by a
small change of its coefficients.
"""
from __future__ import annotations

import warnings

import numpy as np
import torch

import procrustes

from ..data.sequence import DataError, Sequence

BASIS_INITS = ("random", "bmm")
# fewer complete frames than this and BMM's rank and sign rules have too little to work with
MIN_COMPLETE_FRAMES = 10


def _window_units(W: np.ndarray) -> float:
    """The RMS of the centred 2-D points over every frame of W (F, P, 2): windows.py's
    per-window scale, over the whole sequence; BMM's shapes divided by it are in the units
    the network sees."""
    centred = W - W.mean(1, keepdims=True)
    scale = float(np.sqrt((centred ** 2).sum() / (W.shape[0] * W.shape[1])))
    return scale if scale > 0 else 1.0


def complete_frames(sequence: Sequence) -> np.ndarray:
    """The tracks (F', P, 2) of the frames in which every point is observed, in order: BMM needs
    complete tracks, and a basis needs no particular frame, only enough of them."""
    complete = np.asarray(sequence.mask, dtype=bool).all(1)
    if complete.sum() < MIN_COMPLETE_FRAMES:
        raise DataError(f"basis_init='bmm': {sequence.name} has {int(complete.sum())} frames with every point "
                        f"observed, fewer than {MIN_COMPLETE_FRAMES}; BMM needs complete tracks. Use "
                        "basis_init='random'")
    return np.asarray(sequence.W, dtype=np.float64)[complete]


def classical_shape_model(sequences, n_basis: int) -> tuple:
    """(mean (P, 3), basis (n_basis, P, 3), float64 numpy) from BMM's shapes of ``sequences``
    (module docstring), on the frames of each in which every point is observed."""
    from ..baselines.bmm import BMMNotConverged, bmm

    shapes = []
    for sequence in sequences:
        W = complete_frames(sequence)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BMMNotConverged)  # said once below, in basis_init's words
            result = bmm(W)
        if not np.isfinite(result.S).all():
            raise DataError(f"basis_init='bmm': BMM's reconstruction of {sequence.name} is not finite; use "
                            "basis_init='random'")
        if not result.converged:  # only a start, still usable, but the user should know
            warnings.warn(f"basis_init='bmm': BMM did not converge on {sequence.name}; the basis starts from its "
                          "last iterate", RuntimeWarning, stacklevel=2)
        shapes.append(torch.as_tensor(result.S / _window_units(W), dtype=torch.float64))
    result = procrustes.gpa(torch.cat(_one_reflection(shapes)), tol=1e-10, max_iter=500)
    if not bool(result.converged):  # only a start, still usable, but not what the docs describe
        warnings.warn(f"basis_init='bmm': the GPA of BMM's shapes stopped after {int(result.n_iter)} iterations "
                      "without converging; the basis starts from its last iterate", RuntimeWarning, stacklevel=2)
    aligned = result.aligned  # (F, P, 3)
    mean = aligned.mean(0)
    deviations = (aligned - mean).reshape(aligned.shape[0], -1)
    _, singular, directions = torch.linalg.svd(deviations, full_matrices=False)
    k = min(n_basis, directions.shape[0])
    basis = torch.zeros(n_basis, deviations.shape[1], dtype=torch.float64)
    basis[:k] = directions[:k] * (singular[:k, None] / np.sqrt(aligned.shape[0]))
    return mean.numpy(), basis.reshape(n_basis, *mean.shape).numpy()


def _one_reflection(shapes: list) -> list:
    """Each sequence's BMM shapes with the depth reflection that matches the first sequence's:
    BMM leaves one global reflection open per sequence, and a GPA (rotations only) cannot undo
    it, so a mirrored sequence would average with the others into no body at all. Decided on
    each sequence's GPA mean against the first one's, by the smaller residual after a rotation."""
    mirror = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    reference = procrustes.gpa(shapes[0], tol=1e-10, max_iter=500).mean
    chosen = shapes[:1]
    for S in shapes[1:]:
        mean = procrustes.gpa(S, tol=1e-10, max_iter=500).mean
        plain = (procrustes.align_points(mean, reference) - reference).norm()
        mirrored = (procrustes.align_points(mean * mirror, reference) - reference).norm()
        chosen.append(S * mirror if mirrored < plain else S)
    return chosen


@torch.no_grad()
def set_shape_model(shape_layer: torch.nn.Linear, mean: np.ndarray, basis: np.ndarray) -> None:
    """Writes ``mean`` (P, 3) into the layer's bias and ``basis`` (K, P, 3) into its weight's
    columns (weight: (3P, K), so that shape = weight @ coefficients + bias)."""
    K = basis.shape[0]
    if shape_layer.weight.shape != (mean.size, K):
        raise ValueError(f"set_shape_model: the layer maps {shape_layer.weight.shape[1]} coefficients to "
                         f"{shape_layer.weight.shape[0]} coordinates; got a basis of {K} shapes of {mean.shape[0]} points")
    shape_layer.bias.copy_(torch.as_tensor(mean.reshape(-1)))
    shape_layer.weight.copy_(torch.as_tensor(basis.reshape(K, -1).T))
