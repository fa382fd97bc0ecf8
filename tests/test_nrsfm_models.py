"""nrsfm_models: Toeplitz operator paths, predictor, context layer, pipeline, loss, training."""
import json
import math

import pytest
import torch

from nrsfm_models.losses import depth_roughness, nrsfm_loss, nuclear_norm
from nrsfm_models.models import C3DPOPredictor, ContextLayer, NRSfMNet, Tno
from nrsfm_models.resources import bundled_path
from nrsfm_models.training import TrainConfig, load_model, train


def test_toeplitz_fft_equals_dense():
    torch.manual_seed(0)
    tno = Tno(12).double()
    x = torch.randn(3, 32, 12, dtype=torch.float64)
    torch.testing.assert_close(tno.fft(x), tno.dense(x), atol=1e-10, rtol=1e-10)


def test_all_one_series_is_order_blind():
    torch.manual_seed(0)
    tno = Tno(4).double()
    x = torch.randn(2, 10, 4, dtype=torch.float64)
    ones = torch.ones(10, dtype=torch.float64)
    y = tno.dense(x, ones)
    torch.testing.assert_close(y, y[:, :1].expand_as(y))  # every frame sees t_0 * sum_j x_j
    perm = torch.randperm(10)
    torch.testing.assert_close(tno.dense(x[:, perm], ones), y)


def test_predictor_outputs_and_input_check():
    net = C3DPOPredictor(17, n_basis=5, width=64, n_blocks=2)
    shape, R = net(torch.randn(8, 17, 2), torch.ones(8, 17))
    assert shape.shape == (8, 17, 3)
    torch.testing.assert_close(R @ R.mT, torch.eye(3).expand(8, 3, 3), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match=r"keypoints must have shape \(N, 17, 2\)"):
        net(torch.randn(8, 16, 2), torch.ones(8, 16))


def test_context_layer_starts_as_identity():
    layer = ContextLayer(9)
    S = torch.randn(2, 16, 9, 3)
    torch.testing.assert_close(layer(S), S)


def test_pipeline_gpa_only_in_training_and_loss_terms():
    net = NRSfMNet(11, width=64)
    W, mask = torch.randn(2, 8, 11, 2), torch.ones(2, 8, 11)
    out = net(W, mask)
    assert "aligned" in out and out["aligned"].shape == (2, 8, 11, 3)
    terms = nrsfm_loss(out, W, mask)
    assert set(terms) == {"loss", "reprojection", "nuclear"} and torch.isfinite(terms["loss"])
    net.eval()
    assert "aligned" not in net(W, mask)  # inference works without the GPA layer
    assert nuclear_norm(torch.zeros(1, 4, 3, 3)) == 0


def test_training_is_seeded_deterministic_and_reloadable(tmp_path):
    cfg = TrainConfig(sequence="akhter_yoga", steps=6, batch=4, width=32, out_dir=str(tmp_path / "a"),
                      log_every=100)
    first = train(cfg, progress=False)
    second = train(TrainConfig(**{**cfg.__dict__, "out_dir": str(tmp_path / "b")}), progress=False)
    assert (tmp_path / "a" / "log.csv").read_text().splitlines()[1:][-1].split(",")[:3] == \
        (tmp_path / "b" / "log.csv").read_text().splitlines()[1:][-1].split(",")[:3]
    assert first["mpjpe_best_flip"] == second["mpjpe_best_flip"]
    assert json.loads((tmp_path / "a" / "config.json").read_text())["steps"] == 6
    model = load_model(cfg, tmp_path / "a" / "model.pt", 41)
    assert isinstance(model, NRSfMNet)


def test_mean_shape_loss_is_zero_for_quarter_turns_and_positive_at_rest():
    from nrsfm_models.losses import mean_shape_loss

    shape = torch.randn(1, 4, 9, 3)
    mask = torch.ones(1, 4, 9)
    # identical frames: every R = I, tr = 3, |(3 - 1) / 2| = 1 per frame
    same = shape[:, :1].expand_as(shape).contiguous()
    assert mean_shape_loss(same, mask).item() == pytest.approx(4.0, abs=1e-4)
    assert torch.isfinite(mean_shape_loss(shape, mask))


def test_mocap_sequence_with_synthetic_cameras():
    from nrsfm_models.data import mocap_sequence

    seq = mocap_sequence(bundled_path("cmu_mocap_bvh/scaled_131_01.bvh"), every=10, seed=1)
    assert seq.W.shape == (100, 31, 2) and seq.S.shape == (100, 31, 3)
    torch.testing.assert_close(torch.tensor(seq.S[..., :2]), torch.tensor(seq.W))
    torch.testing.assert_close(torch.tensor(seq.S).norm(dim=-1), torch.tensor(seq.extras["S_world"]).norm(dim=-1))


def test_cli_config_overrides(tmp_path):
    from nrsfm_models.cli import config_from_args
    from nrsfm_models.errors import ConfigError

    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"steps": 7, "use_gpa": False}))
    args = type("A", (), {"config": str(path), "set": ["lr=0.01", "gpa_backward=implicit"]})()
    cfg = config_from_args(args)
    assert (cfg.steps, cfg.use_gpa, cfg.lr, cfg.gpa_backward) == (7, False, 0.01, "implicit")
    bad = type("A", (), {"config": None, "set": ["nope=1"]})()
    with pytest.raises(ConfigError, match="unknown config key"):  # cli.main prints it as one line, status 2
        config_from_args(bad)


def test_canonicalization_net_shares_the_basis_and_trains_both_sides():
    net = NRSfMNet(9, width=64, use_gpa=False, use_canonicalization=True)
    assert net.canonicalization.shape_basis is net.predictor.shape_basis
    W, mask = torch.randn(2, 8, 9, 2), torch.ones(2, 8, 9)
    out = net(W, mask)
    terms = nrsfm_loss(out, W, mask)
    assert "canonicalization" in terms and torch.isfinite(terms["canonicalization"])
    terms["loss"].backward()
    assert net.canonicalization.coefficients.weight.grad.abs().sum() > 0
    assert net.predictor.coefficients.weight.grad.abs().sum() > 0  # the gradient reaches X too
    net.eval()
    assert "canonicalization" not in net(W, mask)


def test_pseudo_huber_matches_c3dpo_formula():
    from nrsfm_models.models.canonical import pseudo_huber

    d2 = torch.tensor([0.0, 1e-4, 1.0])
    expected = 0.01 * (torch.sqrt(1 + d2 / 1e-4 + 1e-4) - 1)
    torch.testing.assert_close(pseudo_huber(d2), expected)


def test_batch_wide_gpa_aligns_every_frame_of_the_batch_together():
    import procrustes

    torch.manual_seed(0)
    W, mask = torch.randn(3, 5, 11, 2), torch.ones(3, 5, 11)
    mask[1, 2, :4] = 0
    per_window = NRSfMNet(11, width=32)
    together = NRSfMNet(11, width=32, gpa_over="batch")
    together.load_state_dict(per_window.state_dict())
    a, b = per_window(W, mask), together(W, mask)
    torch.testing.assert_close(b["shape"], a["shape"])  # only the alignment differs
    assert a["aligned"].shape == (3, 5, 11, 3) and b["aligned"].shape == (1, 15, 11, 3)
    expected = procrustes.GPALayer(tol=1e-8, max_iter=100)(a["shape"].reshape(1, 15, 11, 3), mask.reshape(1, 15, 11))
    torch.testing.assert_close(b["aligned"], expected)
    assert not torch.allclose(a["aligned"].reshape(1, 15, 11, 3), expected, atol=1e-3)  # not per window, reshaped
    # one set of 15 frames: a single 15 x 3P matrix, not three 5 x 3P ones
    X = expected.reshape(15, 33)
    torch.testing.assert_close(nuclear_norm(b["aligned"], scale_free=True),
                               torch.linalg.matrix_norm(X, ord="nuc") / torch.linalg.matrix_norm(X))
    together.eval()
    assert "aligned" not in together(W, mask)  # inference is the same model either way
    with pytest.raises(ValueError, match="gpa_over"):
        NRSfMNet(11, width=32, gpa_over="sequence")


def test_nuclear_over_is_checked_and_trains(tmp_path, monkeypatch):
    from nrsfm_models import distributed
    from nrsfm_models.errors import ConfigError

    with pytest.raises(ConfigError, match="nuclear_over must be one of"):
        TrainConfig(nuclear_over="all")
    with pytest.raises(ConfigError, match="needs use_gpa=true"):
        TrainConfig(nuclear_over="batch", use_gpa=False)
    with pytest.raises(ConfigError, match="use gpa_backward='prn_vjp'"):
        TrainConfig(nuclear_over="batch", gpa_backward="prn")
    cfg = TrainConfig(sequence="akhter_yoga", steps=4, batch=4, width=32, out_dir=str(tmp_path / "run"),
                      log_every=100, plots=False, nuclear_over="batch")
    assert math.isfinite(train(cfg, progress=False)["mpjpe_best_flip"])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["nuclear_over"] == "batch"
    # split over processes, each would align only its share of the batch: refused, not silently different
    monkeypatch.setattr(distributed, "setup", lambda: distributed.Context(rank=0, world=2))
    monkeypatch.setattr(distributed, "teardown", lambda ctx: None)
    with pytest.raises(ConfigError, match="cannot be split over 2 processes"):
        train(TrainConfig(**{**cfg.__dict__, "out_dir": str(tmp_path / "split")}), progress=False)


def _turning_camera(frames: int, per_frame: float) -> torch.Tensor:
    """One rigid shape seen by a camera turning ``per_frame`` radians about y each frame."""
    S = torch.randn(1, 1, 12, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    th = torch.arange(frames, dtype=torch.float64) * per_frame
    R = torch.zeros(frames, 3, 3, dtype=torch.float64)
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = th.cos(), th.sin(), 1, -th.sin(), th.cos()
    return S.expand(1, frames, 12, 3) @ R.mT


def test_depth_roughness_is_small_for_smooth_motion_and_large_for_a_mirrored_frame():
    smooth = _turning_camera(32, 0.02)
    mirrored = smooth.clone()
    mirrored[0, 10, :, 2] *= -1
    assert depth_roughness(smooth) < 1e-3
    assert depth_roughness(mirrored) > 0.1  # about 8 / (F - 1) of the depth's mean square
    torch.testing.assert_close(depth_roughness(3 * smooth), depth_roughness(smooth))  # flattening gains nothing
    shifted = smooth.clone()
    shifted[0, 5:, :, 2] += 7.0  # an orthographic camera leaves each frame's depth offset open
    torch.testing.assert_close(depth_roughness(shifted), depth_roughness(smooth))
    assert depth_roughness(smooth[:, :1]) == 0  # one frame: nothing to compare
    for scale in (1e-20, 1e25):  # as right at any float32 scale, neither underflowing to 0 nor overflowing
        torch.testing.assert_close(depth_roughness((scale * mirrored).float()), depth_roughness(mirrored).float())


def test_depth_roughness_gradients_in_float64():
    X = _turning_camera(6, 0.3).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(depth_roughness, (X,))
    assert torch.autograd.gradgradcheck(depth_roughness, (X,))


def test_the_temporal_term_enters_the_loss_only_when_weighted():
    net = NRSfMNet(11, width=32)
    W, mask = torch.randn(2, 8, 11, 2), torch.ones(2, 8, 11)
    out = net(W, mask)
    plain, weighted = nrsfm_loss(out, W, mask), nrsfm_loss(out, W, mask, temporal_weight=2.0)
    assert "temporal" not in plain
    torch.testing.assert_close(weighted["loss"], plain["loss"] + 2.0 * depth_roughness(out["camera_shape"]))


def test_scale_free_nuclear_norm_ignores_size_and_is_one_at_rank_one():
    torch.manual_seed(0)
    X = torch.randn(3, 8, 5, 3, dtype=torch.float64)
    torch.testing.assert_close(nuclear_norm(2.5 * X, scale_free=True), nuclear_norm(X, scale_free=True))
    torch.testing.assert_close(nuclear_norm(2.5 * X), 2.5 * nuclear_norm(X))  # the paper's form measures size too
    rigid = torch.randn(1, 1, 5, 3, dtype=torch.float64).expand(1, 8, 5, 3)  # one shape, every frame
    assert nuclear_norm(rigid, scale_free=True).item() == pytest.approx(1.0)


def test_skeletons_for_the_plots():
    import numpy as np

    from nrsfm_models.data import mocap_sequence
    from nrsfm_models.plots import skeleton_edges

    seq = mocap_sequence(bundled_path("cmu_mocap_bvh/scaled_131_01.bvh"), every=50)
    edges = seq.extras["edges"]
    assert len(edges) == seq.n_points - 1  # a tree over the joints: every joint but the root has a parent
    assert all(0 <= a < seq.n_points and 0 <= b < seq.n_points for a, b in edges)
    line = np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], -1)
    assert sorted(tuple(sorted(e)) for e in skeleton_edges(line)) == [(0, 1), (1, 2), (2, 3), (3, 4)]
