"""Three ways to refine a trained run's reconstruction at test time, without ground truth:
the measurements behind docs/results.md, "Test-time refinements".

    python scripts/refinement_trials.py RUN_DIR [RUN_DIR ...]

For every trained run it prints the Akhter/Dai error of its sequence's reconstruction as the
evaluation gives it (``as is``: window chain and the factorisation's per-frame signs) and of
three refinements of that reconstruction, each keeping the observed x, y:

- ``window ensemble``: each frame's depth averaged over every window (stride 2) that covers
  it, each window's depth first given the sign that agrees with the frame's final one. It
  asks whether the error is the variance of single windows.
- ``BMM shapes``: BMM's nuclear-norm shape step (baselines/bmm.shapes_from_rotations, K from
  the tracks) on the network's own cameras. It asks whether the network's cameras are better
  than its shapes.
- ``bundle adjustment``: the reprojection error minimised (L-BFGS, 300 iterations) over a
  rank-K shape basis, its per-frame coefficients and a rotation correction per frame,
  started from the network's shapes and cameras (K = the run's n_basis). It asks whether the
  network stopped short of a better fit of its own model class.
"""
from __future__ import annotations

import sys

import torch

from nrsfm_models import metrics, stitching
from nrsfm_models.arrays import as_tensor
from nrsfm_models.baselines.bmm import default_rank, shapes_from_rotations
from nrsfm_models.data import windows_at
from nrsfm_models.evaluation import predict, reconstruct_sequence
from nrsfm_models.training import load_run, load_sequence


def window_ensemble(model, seq, window: int, recon: dict, stride: int = 2) -> torch.Tensor:
    """(F, P, 3) camera-frame shapes in the data's units with each frame's depth averaged."""
    starts = stitching.window_starts(seq.n_frames, window, stride)
    windows = windows_at(seq, window, starts)
    shapes = predict(model, windows.W, windows.mask)["camera_shape"].double()
    depth = stitching.centred_depth(shapes * windows.scale.double()[:, None, None, None], windows.mask)
    final = stitching.centred_depth(_in_units(recon), recon["mask"])
    total, count = torch.zeros_like(final), torch.zeros(seq.n_frames, 1, dtype=torch.float64)
    for i, start in enumerate(starts):
        frames = slice(start, start + window)
        agree = torch.where((depth[i] * final[frames]).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        total[frames] += agree * depth[i]
        count[frames] += 1
    return _with_depth(recon, total / count)


def _in_units(recon: dict) -> torch.Tensor:
    return recon["pred"].double() * recon["scale"].double()[:, None, None]


def _with_depth(recon: dict, depth: torch.Tensor) -> torch.Tensor:
    xy = _in_units(recon)[..., :2]
    return torch.cat([xy, depth[..., None]], -1)


def _cameras(recon: dict) -> torch.Tensor:
    U, _, Vh = torch.linalg.svd(recon["rotation"].double())  # float32 output: orthonormalise
    return U @ Vh


def bmm_shapes(seq, recon: dict) -> torch.Tensor:
    R = _cameras(recon).numpy()
    S_world, _ = shapes_from_rotations(seq.W, R, default_rank(seq.W))
    camera = torch.as_tensor(S_world @ R.transpose(0, 2, 1))
    return _with_depth(recon, stitching.centred_depth(camera, recon["mask"]))


def _rotation(v: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(v[:, 0])
    skew = torch.stack([torch.stack([zero, -v[:, 2], v[:, 1]], -1), torch.stack([v[:, 2], zero, -v[:, 0]], -1),
                        torch.stack([-v[:, 1], v[:, 0], zero], -1)], -2)
    return torch.linalg.matrix_exp(skew)


def bundle_adjustment(seq, recon: dict, K: int, iterations: int = 300) -> torch.Tensor:
    W = as_tensor(seq.W, dtype=torch.float64)
    W = W - W.mean(1, keepdim=True)
    R = _cameras(recon)
    camera = recon["camera_shape"].double() * recon["scale"].double()[:, None, None]
    shapes = (camera - camera.mean(1, keepdim=True)) @ R  # camera = shape R^T
    F, P = shapes.shape[:2]
    U, s, Vh = torch.linalg.svd(shapes.reshape(F, -1), full_matrices=False)
    coefficients = (U[:, :K] * s[:K]).contiguous().requires_grad_(True)
    basis = Vh[:K].contiguous().requires_grad_(True)
    correction = torch.zeros(F, 3, dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([coefficients, basis, correction], max_iter=iterations, history_size=50,
                                  line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-14)

    def fitted():
        return (coefficients @ basis).reshape(F, P, 3) @ (_rotation(correction) @ R).transpose(-1, -2)

    def closure():
        optimiser.zero_grad()
        loss = ((fitted()[..., :2] - W) ** 2).mean()
        loss.backward()
        return loss

    optimiser.step(closure)
    with torch.no_grad():
        return _with_depth(recon, stitching.centred_depth(fitted(), recon["mask"]))


def trial(run_dir: str) -> str:
    cfg, model = load_run(run_dir)
    seq = load_sequence(cfg.sequence_paths()[0])
    recon = reconstruct_sequence(model, seq, cfg.window, dilation=cfg.dilation)
    truth = as_tensor(seq.S)
    as_is = _with_depth(recon, stitching.centred_depth(_in_units(recon), recon["mask"]))
    errors = [metrics.akhter_error(x, truth) for x in
              (as_is, window_ensemble(model, seq, cfg.window, recon), bmm_shapes(seq, recon),
               bundle_adjustment(seq, recon, cfg.n_basis))]
    return f"| {run_dir} | " + " | ".join(f"{e:.4f}" for e in errors) + " |"


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    torch.set_num_threads(1)
    print("| run | as is | window ensemble | BMM shapes | bundle adjustment |\n|---|---:|---:|---:|---:|")
    for folder in sys.argv[1:]:
        print(trial(folder), flush=True)
