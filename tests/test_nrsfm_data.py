"""nrsfm_models.data: loaders against the bundled .npz copies and the data README's facts,
the C3DPO JSON format, synthetic cameras and windowing."""
import copy
import dataclasses
import json
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from nrsfm_models.data import (fitting_dilation, load_akhter_mat, load_bvh, load_c3dpo_json, load_npz, make_windows,
                               orthographic_cameras, save_npz, windows_at)
from nrsfm_models.data.sequence import DataError, Sequence

from nrsfm_models.resources import bundled_path
from helpers import with_points_hidden

SHARED_NPZ = Path(__file__).resolve().parents[2] / "shared" / "data" / "npz"
AKHTER_COUNTS = {"drink": (1102, 41), "pickup": (357, 41), "stretch": (370, 41), "yoga": (307, 41), "dance": (264, 75)}


@pytest.mark.parametrize("name", sorted(AKHTER_COUNTS))
def test_akhter_mat_matches_bundled_npz_and_readme_facts(name):
    seq = load_akhter_mat(bundled_path(f"akhter2008/{name}.mat"))
    ref = load_npz(bundled_path(f"npz/akhter_{name}.npz"))
    assert (seq.n_frames, seq.n_points) == AKHTER_COUNTS[name]
    np.testing.assert_array_equal(seq.W, ref.W)
    np.testing.assert_allclose(seq.S, ref.S, atol=1e-12)
    np.testing.assert_allclose(seq.S[..., :2], seq.W, atol=1e-9)  # W = R S per frame
    np.testing.assert_allclose(seq.extras["S_world"].mean(axis=1), 0.0, atol=1e-6 * np.abs(seq.extras["S_world"]).max())
    assert seq.mask.all()


@pytest.mark.skipif(not SHARED_NPZ.is_dir(), reason="needs ../shared/data/npz (not on a user's machine)")
@pytest.mark.parametrize("name", sorted(AKHTER_COUNTS))
def test_akhter_mat_matches_shared_npz(name):
    seq = load_akhter_mat(bundled_path(f"akhter2008/{name}.mat"))
    ref = np.load(SHARED_NPZ / f"akhter_{name}.npz")
    np.testing.assert_array_equal(seq.W, ref["W"])
    np.testing.assert_allclose(seq.S, ref["S_cam"], atol=1e-12)


@pytest.mark.parametrize("name,frames", [("131_01", 995), ("131_02", 1248)])
def test_bvh_forward_kinematics_matches_npz(name, frames):
    pos, names, skeleton = load_bvh(bundled_path(f"cmu_mocap_bvh/scaled_{name}.bvh"))
    ref = np.load(bundled_path(f"npz/cmu_{name}.npz"))
    assert pos.shape == (frames, 31, 3) and names == list(ref["joint_names"])
    np.testing.assert_allclose(pos, ref["S"], atol=1e-9)
    with_ends, _, _ = load_bvh(bundled_path(f"cmu_mocap_bvh/scaled_{name}.bvh"), end_sites=True)
    assert with_ends.shape[1] == 38
    parents = skeleton.parents
    bones = np.linalg.norm(with_ends[:, 1:] - with_ends[:, parents[1:]], axis=-1)
    np.testing.assert_allclose(bones, bones[:1].repeat(frames, 0), atol=1e-12)  # rigid bones


def test_bvh_joint_subset_and_errors(tmp_path):
    pos, names, _ = load_bvh(bundled_path("cmu_mocap_bvh/scaled_131_01.bvh"), joints=["Head", "Hips"])
    assert names == ["Head", "Hips"] and pos.shape == (995, 2, 3)
    with pytest.raises(DataError, match="unknown joints"):
        load_bvh(bundled_path("cmu_mocap_bvh/scaled_131_01.bvh"), joints=["Tail"])
    bad = tmp_path / "bad.bvh"
    bad.write_text("not a bvh")
    with pytest.raises(DataError, match="not a BVH file"):
        load_bvh(bad)
    with pytest.raises(DataError, match="no such file"):
        load_bvh(tmp_path / "missing.bvh")


def test_c3dpo_json_groups_orders_and_checks(tmp_path):
    rng = np.random.default_rng(0)
    entries = []
    for action in ("Walking", "Eating"):
        for frame in rng.permutation(5):
            kp3 = rng.normal(size=(3, 17))
            entries.append({"kp_loc": kp3[:2].tolist(), "kp_vis": [1.0] * 16 + [0.0], "kp_loc_3d": kp3.tolist(),
                            "h36m_info": {"subject": "S9", "action": action, "camera": 1, "frame": int(frame) * 5}})
    path = tmp_path / "h36m_small.json"
    path.write_text(json.dumps({"data": entries}))
    sequences = load_c3dpo_json(path)
    assert len(sequences) == 2
    for seq in sequences:
        assert seq.W.shape == (5, 17, 2) and seq.S.shape == (5, 17, 3) and not seq.mask[:, -1].any()
        np.testing.assert_array_equal(seq.S[..., :2], seq.W)
    walking = next(s for s in sequences if "Walking" in s.name)
    by_frame = {e["h36m_info"]["frame"]: np.asarray(e["kp_loc"]).T for e in entries if e["h36m_info"]["action"] == "Walking"}
    np.testing.assert_array_equal(walking.W, np.stack([by_frame[f] for f in sorted(by_frame)]))  # ordered by frame
    entries[3]["kp_loc"] = entries[3]["kp_loc"][:1]
    path.write_text(json.dumps(entries))
    with pytest.raises(DataError, match="entry 3: expected kp_loc"):
        load_c3dpo_json(path)
    path.write_text("{broken")
    with pytest.raises(DataError, match="not valid JSON"):
        load_c3dpo_json(path)


def test_npz_roundtrip_and_errors(tmp_path):
    seq = Sequence("x", np.random.rand(4, 5, 2), np.ones((4, 5), bool), np.random.rand(4, 5, 3))
    save_npz(seq, tmp_path / "x.npz")
    back = load_npz(tmp_path / "x.npz")
    np.testing.assert_array_equal(back.W, seq.W)
    np.testing.assert_array_equal(back.S, seq.S)
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(DataError, match="not a readable .npz"):
        load_npz(tmp_path / "bad.npz")
    with pytest.raises(DataError, match="mask must have shape"):
        Sequence("y", np.zeros((4, 5, 2)), np.ones((4, 6), bool))


@pytest.mark.parametrize("mode", ["random", "trajectory"])
def test_synthetic_cameras_are_seeded_rotations(mode):
    R = orthographic_cameras(50, mode=mode, seed=3)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.eye(3)[None].repeat(50, 0), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(R, orthographic_cameras(50, mode=mode, seed=3))
    if mode == "trajectory":  # smooth: 1 degree between frames
        step = np.arccos(np.clip((np.einsum("fij,fij->f", R[1:], R[:-1]) - 1) / 2, -1, 1))
        np.testing.assert_allclose(np.rad2deg(step), 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="mode must be"):
        orthographic_cameras(3, mode="spiral")


def test_windows_shapes_normalisation_and_masks():
    seq = load_npz(bundled_path("npz/akhter_yoga.npz"))
    seq = with_points_hidden(seq, np.s_[5, 3])
    w = make_windows(seq, length=32, stride=16)
    assert len(w) == (307 - 32) // 16 + 1 and w.W.shape == (len(w), 32, 41, 2) and w.S.shape == (len(w), 32, 41, 3)
    assert w.mask[0, 5, 3] == 0 and torch.equal(w.start[:3], torch.tensor([0, 16, 32]))
    m = w.mask[..., None]
    centroid = (w.W * m).sum(-2) / m.sum(-2)
    torch.testing.assert_close(centroid, torch.zeros_like(centroid), atol=1e-5, rtol=0)
    rms = torch.sqrt((w.W.square() * m).sum((-3, -2, -1)) / w.mask.sum((-2, -1)))
    torch.testing.assert_close(rms, torch.ones_like(rms), atol=1e-5, rtol=0)
    assert (w.W[0, 5, 3] == 0).all()  # invisible points carry nothing
    np.testing.assert_allclose(w.S[..., :2].numpy(), w.W.numpy(), atol=1e-5)  # still W = S[..., :2]
    with pytest.raises(DataError, match="fewer than one window"):
        make_windows(seq, length=400)


@pytest.mark.parametrize("dilation, stride", [(2, 8), (3, 8), (4, 8), (4, 2)])
def test_dilated_windows_space_their_frames_and_cover_every_residue(dilation, stride):
    seq = load_npz(bundled_path("npz/akhter_yoga.npz"))
    w = make_windows(seq, length=16, stride=stride, dilation=dilation)
    starts = w.start.numpy()
    assert set(starts % dilation) == set(range(dilation))  # no residue left out of training
    for r in range(dilation):
        gaps = np.diff(starts[starts % dilation == r])
        assert (gaps == max(1, stride // dilation) * dilation).all()
    assert starts.max() + 15 * dilation < seq.n_frames
    i = len(w) // 2
    frames = starts[i] + dilation * np.arange(16)
    expected = windows_at(seq, 16, [starts[i]], dilation=dilation)
    torch.testing.assert_close(w.W[i], expected.W[0])
    np.testing.assert_allclose(w.S[i, :, :, :2].numpy(), w.W[i].numpy(), atol=1e-5)
    # the window holds those frames: its centred ground truth, up to the window's one scale
    gt = seq.S[frames] - seq.S[frames].mean(1, keepdims=True)
    np.testing.assert_allclose(w.S[i].numpy() * float(w.scale[i]), gt, atol=1e-3 * np.abs(gt).max())
    with pytest.raises(DataError, match="16 frames 40 apart"):
        make_windows(seq, length=16, dilation=40)
    with pytest.raises(ValueError, match="dilation must be >= 1"):
        make_windows(seq, length=16, dilation=0)


def test_fitting_dilation_lowers_the_spacing_for_short_sequences():
    assert fitting_dilation(300, 32, 4) == 4
    assert fitting_dilation(100, 32, 4) == 3
    assert fitting_dilation(40, 32, 4) == 1
    assert fitting_dilation(10, 32, 4) == 1  # shorter than a window: the window shrinks instead


def test_a_sequence_cannot_be_changed_after_its_checks():
    # A NaN written into W after construction used to reach the model and spoil its frame.
    W = np.random.default_rng(0).normal(size=(4, 5, 2))
    S = np.zeros((4, 5, 3))
    seq = Sequence("s", W, np.ones((4, 5)), S)
    for name in ("W", "mask", "S"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(seq, name)[0, 0] = np.nan
        with pytest.raises(AttributeError, match=rf"Sequence\.{name} was checked.*dataclasses\.replace"):
            setattr(seq, name, getattr(seq, name).copy())
    # the caller's arrays are the caller's: copied, not frozen
    assert W.flags.writeable and S.flags.writeable
    W[0, 0] = 7.0
    assert seq.W[0, 0, 0] != 7.0
    # the way to change one is a new sequence, checked again: the NaN point becomes unobserved
    spoiled = W.copy()
    spoiled[1, 2] = np.nan
    changed = dataclasses.replace(seq, W=spoiled)
    assert not changed.mask[1, 2] and np.isfinite(changed.W).all() and changed.mask.sum() == 19
    seq.extras["note"] = "metadata stays free"  # only the checked arrays are guarded
    for copied in (pickle.loads(pickle.dumps(seq, protocol=4)), copy.deepcopy(seq)):
        assert not any(getattr(copied, name).flags.writeable for name in ("W", "mask", "S"))
        np.testing.assert_array_equal(copied.W, seq.W)


@pytest.mark.parametrize("name, shape", [("S", (4, 5, 3)), ("cameras", (4, 2, 3))])
def test_ground_truth_must_be_complete_and_say_where_it_is_not(name, shape):
    W, mask = np.zeros((4, 5, 2)), np.ones((4, 5))
    truth = np.random.default_rng(1).normal(size=shape)
    Sequence("t", W, mask, **{name: truth})  # complete truth is accepted
    spoiled = truth.copy()
    spoiled[2].flat[1] = np.nan
    spoiled[3].flat[0] = np.inf
    with pytest.raises(DataError, match=rf"t: {name} \(ground truth\) is NaN or infinite in 2 of 4 frames \(frames 2, 3, counted from 0\)"):
        Sequence("t", W, mask, **{name: spoiled})
    with pytest.raises(DataError, match=rf"{name} must have shape {re.escape(str(shape))}"):
        Sequence("t", W, mask, **{name: truth[:, :1]})
    for wrong in (truth.astype(str), truth.astype(complex)):
        with pytest.raises(DataError, match=f"{name} must be a real numeric array"):
            Sequence("t", W, mask, **{name: wrong})


@pytest.mark.parametrize("key", ["S_world", "S_akhter_recon"])
def test_world_frame_truth_in_extras_gets_the_same_checks(key):
    W, mask = np.zeros((4, 5, 2)), np.ones((4, 5))
    truth = np.random.default_rng(2).normal(size=(4, 5, 3))
    given = {key: truth, "edges": [(0, 1)]}
    seq = Sequence("t", W, mask, extras=given)
    np.testing.assert_array_equal(seq.extras[key], truth)
    assert seq.extras[key] is not truth and truth.flags.writeable and not seq.extras[key].flags.writeable  # as for S
    spoiled = truth.copy()
    spoiled[1, 4, 2] = np.nan
    with pytest.raises(DataError, match=rf"t: extras\['{key}'\] \(ground truth\) is NaN or infinite in 1 of 4 frames "
                                        r"\(frames 1, counted from 0\)"):
        Sequence("t", W, mask, extras={key: spoiled})
    with pytest.raises(DataError, match=rf"extras\['{key}'\] must have shape \(4, 5, 3\)"):
        Sequence("t", W, mask, extras={key: truth[:3]})
    for copied in (pickle.loads(pickle.dumps(seq, protocol=4)), copy.deepcopy(seq)):
        assert not copied.extras[key].flags.writeable and copied.extras["edges"] == [(0, 1)]
    for change in (lambda e: e.__setitem__(key, spoiled), lambda e: e.update({key: spoiled}), lambda e: e.pop(key),
                   lambda e: e.setdefault(key, spoiled), lambda e: e.__delitem__(key), lambda e: e.clear(),
                   lambda e: e.__ior__({key: spoiled}), lambda e: e.update((k, v) for k, v in [(key, spoiled)])):
        with pytest.raises(TypeError, match=rf"extras\['{key}'\] was checked when the sequence was made"):
            change(seq.extras)
    with pytest.raises(AttributeError, match="Sequence.extras was checked"):
        seq.extras = {key: spoiled}
    seq.extras["note"] = "other keys stay free"
    extras = seq.extras
    extras |= {"fps": 30}
    extras.update((k, v) for k, v in [("units", "mm")])  # an iterator is read once, not lost
    assert seq.extras["fps"] == 30 and seq.extras["units"] == "mm" and seq.extras[key] is not spoiled
    changed = dataclasses.replace(seq, extras={**seq.extras, key: truth + 1})
    np.testing.assert_array_equal(changed.extras[key], truth + 1)


def test_the_tracks_fingerprint_keeps_the_scheme_saved_runs_recorded():
    # saved runs are recognised by this digest (experiments.finished_run): a change of scheme
    # would retrain every run of `nrsfm results`
    import hashlib

    from nrsfm_models.data import Sequence

    W = np.arange(24, dtype=np.float32).reshape(3, 4, 2)
    mask = np.ones((3, 4), bool)
    mask[1, 2] = False
    expected = hashlib.sha256()
    for array in (W.astype(np.float64), mask):
        expected.update(str(array.shape).encode())
        expected.update(array.tobytes())
    assert Sequence("s", W, mask).tracks_fingerprint() == expected.hexdigest()
