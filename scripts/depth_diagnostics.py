"""Per-frame depth diagnostics of trained runs, and CMU takes seen by faster cameras: the
measurements behind docs/results.md, "Why frames fail one by one".

    python scripts/depth_diagnostics.py take 131_01 5 take_5deg.npz   # the take, camera at 5 deg/frame
    nrsfm train --set sequence=take_5deg.npz --set out_dir=runs/take_5deg
    python scripts/depth_diagnostics.py runs RUN_DIR [RUN_DIR ...]     # per-frame depth against the truth

For every run it prints, every 4th frame, the correlation of the predicted and true centred
depth (sign flips show as negative values) and the ratio of their spreads (flattened depth
shows as values below 1), then the whole sequence's Akhter/Dai error and the zero-depth floor.
"""
from __future__ import annotations

import sys

import numpy as np
import torch


def write_take(take: str, degrees: float, out: str, seed: int = 0) -> None:
    from nrsfm_models import atomic
    from nrsfm_models.data.mocap import mocap_sequence
    from nrsfm_models.resources import sequence_path

    seq = mocap_sequence(sequence_path(f"cmu_mocap_bvh/scaled_{take}.bvh"), every=4, seed=seed,
                         degrees_per_frame=degrees)
    atomic.save_npz(out, W=seq.W, mask=seq.mask, S=seq.S)
    print(f"{out}: {seq.n_frames} frames, {seq.n_points} points, camera {degrees:g} deg/frame")


def depth_agreement(pred: torch.Tensor, gt: torch.Tensor):
    """(F,) correlation of centred depths and (F,) ratio of their spreads."""
    p, g = pred.double(), gt.double()
    p, g = p - p.mean(1, keepdim=True), g - g.mean(1, keepdim=True)
    pz, gz = p[..., 2], g[..., 2]
    corr = (pz * gz).sum(-1) / (pz.norm(dim=-1) * gz.norm(dim=-1)).clamp_min(1e-300)
    return corr, pz.norm(dim=-1) / gz.norm(dim=-1).clamp_min(1e-300)


def diagnose(run_dir: str) -> None:
    from nrsfm_models.evaluation import reconstruct_sequence, score, zero_depth_error
    from nrsfm_models.training import load_run, load_sequence

    torch.set_num_threads(1)
    cfg, model = load_run(run_dir)
    seq = load_sequence(cfg.sequence_paths()[0])
    recon = reconstruct_sequence(model, seq, cfg.window, dilation=cfg.dilation)
    corr, spread = depth_agreement(recon["pred"], recon["gt"])
    scores = score(recon, seq)
    print(f"{run_dir}: Akhter/Dai {scores['akhter_error']:.4f} (zero depth {zero_depth_error(seq):.4f}), "
          f"e3D (orth.) {scores['e3d_orthogonal']:.4f}, mirrored {scores['mirrored_fraction']:.3f}")
    print("  depth correlation, every 4th frame:", " ".join(f"{c:+.2f}" for c in corr[::4].tolist()))
    print("  depth spread ratio, every 4th frame:", " ".join(f"{s:.2f}" for s in spread[::4].tolist()))
    print(f"  frames with |correlation| < 0.5: {float((corr.abs() < 0.5).double().mean()):.3f}; "
          f"median spread ratio {float(np.median(spread.numpy())):.2f}")


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "take" and len(sys.argv) == 5:
        write_take(sys.argv[2], float(sys.argv[3]), sys.argv[4])
    elif len(sys.argv) >= 3 and sys.argv[1] == "runs":
        for run in sys.argv[2:]:
            diagnose(run)
    else:
        print(__doc__)
        raise SystemExit(2)
