"""Does the training objective single out the truth? The record behind docs/results.md, "The
objective at the truth".

    python scripts/objective_at_truth.py truth SEQUENCE [SEQUENCE ...]   # exact fits of the tracks
    python scripts/objective_at_truth.py runs RUN_DIR [RUN_DIR ...]      # trained models against the truth

The loss is alpha * reprojection + beta * the scale-free nuclear norm of each GPA-aligned window
(losses.py). Over the windows training draws (32 frames, stride 8, the defaults):

* ``truth``: the nuclear term of reconstructions that all fit the tracks exactly (reprojection 0):
  the truth, zero depth, the truth's depth halved and doubled, the truth with every other frame
  mirrored; and BMM's reconstruction with its own reprojection. Where an exact fit other than
  the truth scores lower, the objective's minimum is not the truth, whatever the optimiser does.
* ``runs``: each run's model (eval mode, GPA on) on its training windows, against the truth:
  reprojection, nuclear term and the weighted loss of both, with the run's Akhter/Dai error
  (scored as `nrsfm eval` scores it).
  Where the truth's loss is lower, the training stopped above it: an optimisation shortfall,
  not an objective that prefers the wrong shapes.
"""
from __future__ import annotations

import sys
import warnings

import numpy as np
import torch

WINDOW, STRIDE = 32, 8  # the TrainConfig defaults


def objective_terms(sequence, S: np.ndarray, window: int = WINDOW, stride: int = STRIDE, dilation: int = 1) -> tuple:
    """(reprojection, scale-free nuclear term) of camera-frame shapes S (F, P, 3) as a
    reconstruction of ``sequence``, over its training windows, in float64."""
    import procrustes
    from nrsfm_models.data import Sequence, make_windows
    from nrsfm_models.losses import nuclear_norm, reprojection_error

    windows = make_windows(Sequence(sequence.name, sequence.W, sequence.mask, S), window, stride,
                           dtype=torch.float64, dilation=dilation)
    aligned = procrustes.gpa(windows.S, windows.mask).aligned
    return (reprojection_error(windows.W, windows.mask, windows.S).item(),
            nuclear_norm(aligned, scale_free=True).item())


def exact_fits(sequence) -> dict:
    """Camera-frame reconstructions of ``sequence`` (which must have its truth) that reproduce
    its tracks exactly, and BMM's, which need not."""
    from nrsfm_models.baselines.bmm import bmm

    S = np.asarray(sequence.S, dtype=np.float64)
    S = S - S.mean(1, keepdims=True)
    mirrored = S.copy()
    mirrored[::2, :, 2] *= -1
    fits = {"truth": S, "zero depth": S * [1, 1, 0], "depth x0.5": S * [1, 1, 0.5], "depth x2": S * [1, 1, 2],
            "every other frame mirrored": mirrored}
    if np.asarray(sequence.mask).all():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # said in the row's name instead
            result = bmm(sequence)
        fits["BMM" if result.converged else "BMM (not converged)"] = result.S
    return fits


def model_against_truth(run_dir) -> dict:
    """A trained run's objective on its own training windows against the truth's."""
    from nrsfm_models.data import fitting_dilation, make_windows
    from nrsfm_models.data.tracks import load_sequence
    from nrsfm_models.evaluation import report
    from nrsfm_models.losses import nuclear_norm, reprojection_error
    from nrsfm_models.training import load_run

    cfg, model = load_run(run_dir)
    paths = cfg.sequence_paths()
    if len(paths) != 1:
        raise SystemExit(f"{run_dir}: trained on {len(paths)} sequences; this compares a run with one sequence's truth")
    sequence = load_sequence(paths[0])
    if sequence.S is None:
        raise SystemExit(f"{run_dir}: {sequence.name} has no ground truth to compare with")
    dilation = fitting_dilation(sequence.n_frames, cfg.window, cfg.dilation)  # the windows training drew from
    windows = make_windows(sequence, cfg.window, cfg.stride, dilation=dilation)
    model.eval()
    with torch.no_grad():
        out = model(windows.W, windows.mask, with_gpa=True)
        model_terms = (reprojection_error(windows.W, windows.mask, out["camera_shape"]).item(),
                       nuclear_norm(out["aligned"], scale_free=True).item())
    truth_terms = objective_terms(sequence, sequence.S, cfg.window, cfg.stride, dilation)
    loss = lambda terms: cfg.alpha * terms[0] + cfg.beta * terms[1]  # noqa: E731
    # scored now, as `nrsfm eval` scores it: a metrics.json written under older evaluation rules can differ
    scored = report(model, [sequence], min(cfg.window, sequence.n_frames), dilation=cfg.dilation)
    return {"reprojection": model_terms[0], "nuclear": model_terms[1], "loss": loss(model_terms),
            "truth_reprojection": truth_terms[0], "truth_nuclear": truth_terms[1], "truth_loss": loss(truth_terms),
            "akhter_error": scored["per_sequence"][sequence.name]["akhter_error"]}


def main(argv) -> int:
    if len(argv) < 2 or argv[0] not in ("truth", "runs"):
        print(__doc__)
        return 2
    torch.set_num_threads(1)
    if argv[0] == "truth":
        from nrsfm_models.data.tracks import load_sequence

        for reference in argv[1:]:
            sequence = load_sequence(reference)
            cells = []
            for name, S in exact_fits(sequence).items():
                reprojection, nuclear = objective_terms(sequence, S)
                shown = f", reprojection {reprojection:.4f}" if name.startswith("BMM") else ""
                cells.append(f"{name}: nuclear {nuclear:.4f}{shown}")
            print(f"{sequence.name} | " + " | ".join(cells), flush=True)
    else:
        for run_dir in argv[1:]:
            row = model_against_truth(run_dir)
            print(f"{run_dir} | " + " | ".join(f"{k} {v:.4f}" for k, v in row.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
