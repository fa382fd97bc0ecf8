"""How much of a run's error is the per-frame depth sign, and what other sign rules would give:
the measurements behind docs/results.md, "What the depth sign costs".

    python scripts/sign_diagnostics.py RUN_DIR [RUN_DIR ...]

For every trained run it prints the Akhter/Dai error and the mirrored fraction of five
reconstructions of its sequence:

- ``none``: the window chain only (no per-frame signs);
- ``factorisation``: the evaluation's default, each frame's sign from BMM on the same tracks
  (reference_signs.py);
- ``repair``: the GPA-mean repair (``consistent_frame_signs`` with its defaults);
- ``no hysteresis``: the same descent searched with margin 0 (each frame takes the sign that
  fits the GPA mean better), kept only where its evidence clears the shipped repair's bar
  (1 / (1 - frame_signs.MARGIN));
- ``truth``: every frame given the sign the ground truth says. This one uses the ground truth:
  it bounds what any sign rule can reach with the model's shapes, and is no method.
"""
from __future__ import annotations

import sys

import torch


def diagnose(run_dir: str) -> None:
    from nrsfm_models import metrics, stitching
    from nrsfm_models.evaluation import reconstruct_sequence, score, with_frame_signs
    from nrsfm_models.frame_signs import MARGIN, consistent_frame_signs
    from nrsfm_models.training import load_run, load_sequence

    cfg, model = load_run(run_dir)
    seq = load_sequence(cfg.sequence_paths()[0])
    recon = reconstruct_sequence(model, seq, cfg.window, frame_signs="none", dilation=cfg.dilation)
    in_units = recon["pred"].double() * recon["scale"].double()[:, None, None]
    shipped = consistent_frame_signs(in_units, recon["mask"])
    searched = consistent_frame_signs(in_units, recon["mask"], margin=0.0)
    wrong = metrics.mirrored_frames(recon["pred"], recon["gt"], recon["mask"]).bool()
    factorised = with_frame_signs(recon, seq, "factorisation")
    flips = {"none": torch.zeros_like(wrong), "factorisation": factorised["frame_signs"] < 0, "repair": shipped.signs < 0,
             "no hysteresis": (searched.signs < 0) & (searched.evidence >= 1 / (1 - MARGIN)), "truth": wrong}
    cells = []
    for name, flip in flips.items():
        s = score(stitching.mirror_where(recon, flip), seq)
        cells.append(f"{name} {s['akhter_error']:.4f} ({s['mirrored_fraction']:.3f})")
    print(f"{run_dir}: " + " | ".join(cells) + f" | evidence {shipped.evidence:.2f} / {searched.evidence:.2f}", flush=True)


def main(argv) -> None:
    if not argv:
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    for run_dir in argv:
        diagnose(run_dir)


if __name__ == "__main__":
    main(sys.argv[1:])
