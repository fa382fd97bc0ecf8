"""scripts/refinement_trials.py, the record behind docs/results.md "Test-time refinements":
each refinement runs on a trained run and keeps the observed x, y."""
from __future__ import annotations

import numpy as np
import torch

from helpers import load_script
from nrsfm_models import experiments
from nrsfm_models.evaluation import reconstruct_sequence, score
from nrsfm_models.training import load_run, load_sequence

def _script():
    return load_script("refinement_trials")


def test_every_refinement_keeps_the_observations_and_the_row_reads_back(tmp_path):
    trials = _script()
    experiments.run(dict(batch=4, width=32, log_every=100, plots=False), "akhter_pickup", 5, tmp_path / "run",
                    progress=False)
    cfg, model = load_run(tmp_path / "run")
    seq = load_sequence(cfg.sequence_paths()[0])
    recon = reconstruct_sequence(model, seq, cfg.window)
    observed = torch.as_tensor(seq.W - seq.W.mean(1, keepdims=True))
    for refined in (trials.window_ensemble(model, seq, cfg.window, recon), trials.bmm_shapes(seq, recon),
                    trials.bundle_adjustment(seq, recon, cfg.n_basis, iterations=5)):
        assert refined.shape == (seq.n_frames, seq.n_points, 3) and bool(refined.isfinite().all())
        np.testing.assert_allclose(refined[..., :2], observed, atol=1e-4)
        assert np.allclose(refined[..., 2].mean(-1), 0.0, atol=1e-9)  # depth centred per frame
    row = trials.trial(str(tmp_path / "run"))
    values = [float(v) for v in row.strip().strip("|").split("|")[1:]]
    assert len(values) == 4 and all(np.isfinite(values))
    assert abs(values[0] - score(recon, seq)["akhter_error"]) < 0.05 * values[0]  # "as is" is the evaluation's
