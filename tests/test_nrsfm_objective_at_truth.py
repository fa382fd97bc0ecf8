"""scripts/objective_at_truth.py, the record behind docs/results.md "The objective at the truth":
the nuclear term of exact fits of the tracks, and a trained run's objective against the truth's."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from helpers import load_script
from nrsfm_models import experiments
from nrsfm_models.data import Sequence


def _script():
    return load_script("objective_at_truth")


def rigid_turning(F=64, P=10, seed=0):
    rng = np.random.default_rng(seed)
    shape = rng.standard_normal((P, 3))
    R = Rotation.from_rotvec(np.radians(5.0) * np.arange(F)[:, None] * [0.0, 1.0, 0.0]).as_matrix()
    S = np.einsum("fij,pj->fpi", R, shape - shape.mean(0))
    return Sequence("rigid", S[..., :2], np.ones((F, P), bool), S)


def test_a_rigid_truth_is_rank_one_and_its_exact_alternatives_are_not():
    script = _script()
    sequence = rigid_turning()
    terms = {name: script.objective_terms(sequence, S) for name, S in script.exact_fits(sequence).items()}
    assert set(terms) == {"truth", "zero depth", "depth x0.5", "depth x2", "every other frame mirrored", "BMM"}
    assert terms["BMM"][0] < 1e-4  # a rigid body is BMM's exact case, up to its iterations' tolerances
    for name in ("truth", "zero depth", "depth x0.5", "depth x2", "every other frame mirrored"):
        assert terms[name][0] < 1e-12, name  # every one reproduces the tracks
    assert terms["truth"][1] == pytest.approx(1.0, abs=1e-6)  # aligned, one shape: |X|_* = |X|_F
    assert min(v[1] for k, v in terms.items() if k not in ("truth", "BMM")) > 1.05


def test_a_trained_run_is_compared_with_its_truth(tmp_path, capsys):
    script = _script()
    experiments.run(dict(batch=4, width=32, log_every=100, plots=False), "akhter_pickup", 5, tmp_path / "run",
                    progress=False)
    row = script.model_against_truth(tmp_path / "run")
    assert row["truth_reprojection"] < 1e-9 < row["reprojection"]  # noise-free tracks; 5 steps fit little
    assert row["truth_loss"] == pytest.approx(0.1 * row["truth_nuclear"])  # the defaults' beta, reprojection 0
    assert row["loss"] == pytest.approx(9.0 * row["reprojection"] + 0.1 * row["nuclear"])
    assert script.main(["runs", str(tmp_path / "run")]) == 0
    assert "truth_loss" in capsys.readouterr().out
    assert script.main([]) == 2


def test_a_pooled_run_is_refused_by_name(tmp_path):
    from nrsfm_models.config import TrainConfig
    from nrsfm_models.training import train

    train(TrainConfig(sequence=["akhter_pickup", "akhter_yoga"], steps=2, batch=4, width=32, plots=False,
                      log_every=100, out_dir=str(tmp_path / "pooled")), progress=False)
    with pytest.raises(SystemExit, match="trained on 2 sequences"):
        _script().model_against_truth(tmp_path / "pooled")
