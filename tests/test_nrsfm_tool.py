"""nrsfm as a tool: runs are never lost (refused folders, kill -9 and SIGTERM then --resume,
atomic writes on a full disk, no matplotlib), user errors are one line, and reconstruct exports
a user's tracks (NaN for missing points) in the input's units."""
import csv
import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from nrsfm_models import atomic
from nrsfm_models.cli import main
from nrsfm_models.config import TrainConfig
from nrsfm_models.data.sequence import DataError
from nrsfm_models.data.tracks import load_sequence, load_tracks_csv, save_tracks_csv
from nrsfm_models.errors import ConfigError, OutputError, RunFolderError
from nrsfm_models.reconstruct import load_reconstruction
from nrsfm_models.training import train

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(sequence="akhter_yoga", steps=8, batch=4, width=32, log_every=100, plots=False)


def losses(run_dir: Path) -> list:
    with (run_dir / "log.csv").open() as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def cli(*args, timeout=300):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "nrsfm_models", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_train_refuses_a_non_empty_run_folder_and_keeps_its_files(tmp_path):
    cfg = TrainConfig(**TINY, out_dir=str(tmp_path / "run"))
    train(cfg, progress=False)
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}
    with pytest.raises(RunFolderError, match="not empty: continue it with --resume, replace it with --overwrite"):
        train(replace(cfg, steps=4), progress=False)
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == before  # nothing touched
    train(replace(cfg, steps=4), progress=False, overwrite=True)
    assert len(losses(tmp_path / "run")) == 4
    with pytest.raises(RunFolderError, match="exclude each other"):
        train(cfg, progress=False, resume=True, overwrite=True)


def test_checkpoints_are_on_by_default():
    cfg = TrainConfig()
    assert cfg.checkpoint_every > 0 and 0 < cfg.checkpoint_seconds <= 60


def _wait_for_rows(run_dir: Path, proc, rows: int):
    deadline = time.time() + 120
    while time.time() < deadline:
        assert proc.poll() is None, "the run ended before it could be interrupted: make it longer"
        if (run_dir / "checkpoint.pt").is_file() and (run_dir / "log.csv").is_file() and \
                len((run_dir / "log.csv").read_text().splitlines()) > rows:
            return
        time.sleep(0.05)
    raise AssertionError("the run made no progress")


INTERRUPTED_RUN = ["--set", "sequence=akhter_yoga", "--set", "batch=4", "--set", "width=32", "--set", "plots=false",
                   "--set", "steps=300", "--set", "checkpoint_every=20", "--set", "lr_milestones=[0.5]", "--quiet"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "run"
    whole = cli("train", *INTERRUPTED_RUN, "--set", f"out_dir={out}")
    assert whole.returncode == 0, whole.stderr
    return out


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM", "SIGINT"])
def test_an_interrupted_run_resumes_to_the_uninterrupted_numbers(tmp_path, how, uninterrupted):
    """kill -9 loses at most the steps since the last checkpoint; SIGTERM (and Ctrl-C) write one
    first. Either way --resume reaches exactly the numbers of an uninterrupted run."""
    keys, whole = INTERRUPTED_RUN, uninterrupted
    run = tmp_path / "cut"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "nrsfm_models", "train", *keys, "--set", f"out_dir={run}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _wait_for_rows(run, proc, 45)
    proc.send_signal(getattr(signal, how))
    _, err = proc.communicate(timeout=60)
    done = len(losses(run))
    assert done < 300
    if how == "SIGKILL":
        assert proc.returncode == -signal.SIGKILL
    else:  # Ctrl-C or kill: a checkpoint of the very step it stopped at, and one line saying so
        assert proc.returncode == 130, err
        assert err.strip().splitlines()[-1].startswith(f"nrsfm: stopped: {how} at step ") and "--resume" in err
        assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == done
    again = cli("train", *keys, "--set", f"out_dir={run}")  # without --resume: refused, files kept
    assert again.returncode == 2 and "not empty" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    resumed = cli("train", *keys, "--set", f"out_dir={run}", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert losses(run) == losses(whole)  # bit-exact, every step
    a = torch.load(whole / "model.pt", weights_only=True)
    b = torch.load(run / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((run / "metrics.json").read_text())["mpjpe_best_flip"] == \
        json.loads((whole / "metrics.json").read_text())["mpjpe_best_flip"]


def test_a_cut_last_log_row_is_dropped_on_resume(tmp_path):
    cfg = TrainConfig(**TINY, checkpoint_every=3, out_dir=str(tmp_path / "run"))
    train(cfg, progress=False, until=4)
    whole = losses(tmp_path / "run")
    with (tmp_path / "run" / "log.csv").open("a") as f:
        f.write("5,0.12")  # what a kill -9 mid-append leaves
    train(cfg, progress=False, resume=True)  # the checkpoint is at step 4
    assert losses(tmp_path / "run")[:4] == whole and len(losses(tmp_path / "run")) == 8


def test_a_full_disk_is_one_error_naming_the_file_and_keeps_the_previous_one(tmp_path, monkeypatch):
    target = tmp_path / "checkpoint.pt"
    atomic.save_torch(target, {"step": 1})
    previous = target.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(OutputError, match=f"cannot write {target}: No space left on device"):
        atomic.save_torch(target, {"step": 2})
    assert target.read_bytes() == previous and sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        main(["train", "--set", "steps=2", "--set", "width=32", "--set", "batch=4", "--set", "sequence=akhter_yoga",
              "--set", f"out_dir={tmp_path / 'run'}", "--quiet"])
    assert stop.value.code == 2


def test_without_matplotlib_training_keeps_its_metrics(tmp_path, monkeypatch, capsys):
    import nrsfm_models.plots as plots

    monkeypatch.setattr(plots, "have_matplotlib", lambda: False)
    result = train(TrainConfig(**{**TINY, "plots": True}, out_dir=str(tmp_path)), progress=False)
    assert json.loads((tmp_path / "metrics.json").read_text())["mpjpe_best_flip"] == result["mpjpe_best_flip"]
    assert "matplotlib is not installed" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize("key, value, message", [
    ("steps", True, "steps must be a positive integer"), ("checkpoint_every", -1, "checkpoint_every must be an integer >= 0"),
    ("eval_every", -5, "eval_every must be an integer >= 0"), ("seed", -1, "seed must be an integer >= 0"),
    ("seed", 1.5, "seed must be"), ("lr", 0, "lr must be a number > 0"), ("lr", "fast", "lr must be"),
    ("alpha", -1.0, "alpha must be a number >= 0"), ("beta", float("nan"), "beta must be"),
    ("lr_milestones", 0.5, "lr_milestones must be a list"), ("sequence", 3, "sequence must be"),
    ("sequence", [], "sequence must be"), ("use_gpa", "yes", "use_gpa must be true or false"),
    ("checkpoint_seconds", -1, "checkpoint_seconds must be"), ("device", "tpu", "device must be"),
    ("hide_points", 1.0, r"hide_points must be a probability in \[0, 1\)"), ("hide_points", -0.1, "hide_points must be"),
])
def test_every_config_field_is_typed_and_range_checked(key, value, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**{key: value})


@pytest.mark.parametrize("argv, message", [
    (["train", "--config", "nope"], "bundled configs: akhter"),
    (["train", "--set", "steps=true"], "steps must be a positive integer"),
    (["train", "--set", "sequence=missing.npz"], "no such file and no bundled sequence"),
    (["train", "--resume", "--set", "out_dir=OUT"], "nothing to resume"),
    (["train", "--until", "-1"], "until must be a step >= 1"),
    (["train", "--threads", "0"], "--threads must be >= 1"),
    (["eval", "OUT"], "not a run folder"),
    (["reconstruct", "missing.npz", "--out", "x.npz"], "no such file"),
    (["reconstruct", "akhter_yoga", "--out", "x.txt"], "must name an .npz"),
])
def test_user_errors_are_one_line_with_status_2(tmp_path, capsys, argv, message):
    argv = [a.replace("OUT", str(tmp_path / "none")) for a in argv]
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(Exception, match=message.replace("(", r"\(")):  # --debug: the exception itself
        main(argv + ["--debug"])


def test_cuda_on_a_cpu_build_is_a_config_error(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="device is 'cuda'"):
        train(TrainConfig(**TINY, device="cuda", out_dir=str(tmp_path)), progress=False)


def test_train_help_lists_the_config_keys_and_formats(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for key in ("checkpoint_seconds", "nuclear_scale_free", "lr_milestones", ".csv", "frame,point,x,y"):
        assert key in out
    with pytest.raises(SystemExit):
        main(["reconstruct", "--help"])
    out = capsys.readouterr().out
    assert "rotations (F, 3, 3)" in out and "reprojection_error" in out


def _tracks_with_holes(tmp_path, nan: bool):
    """akhter_yoga's 2-D tracks in pixel-like units (x 40 + offset), ground truth removed, and
    10 % of the points missing: NaN in W, or a 0 in the mask."""
    seq = load_sequence("akhter_yoga")
    rng = np.random.default_rng(0)
    hidden = rng.random(seq.mask.shape) < 0.1
    W = seq.W * 40 + np.array([320.0, 240.0])
    if nan:
        W[hidden] = np.nan
        np.savez(tmp_path / "tracks.npz", W=W)
    else:
        np.savez(tmp_path / "tracks.npz", W=W, mask=~hidden)
    return seq, W, hidden


@pytest.mark.parametrize("nan", [True, False])
def test_missing_points_train_and_reconstruct_in_the_input_units(tmp_path, nan, capsys):
    seq, W, hidden = _tracks_with_holes(tmp_path, nan)
    loaded = load_sequence(tmp_path / "tracks.npz")
    assert np.array_equal(loaded.mask, ~hidden) and np.isfinite(loaded.W).all() and loaded.S is None
    run = tmp_path / "run"
    result = train(TrainConfig(**{**TINY, "sequence": str(tmp_path / "tracks.npz")}, out_dir=str(run)), progress=False)
    assert math_finite(result["reprojection"])  # no ground truth: still a metric, never an empty file
    assert json.loads((run / "metrics.json").read_text())["reprojection"] == result["reprojection"]
    main(["reconstruct", str(tmp_path / "tracks.npz"), "--model", str(run), "--out", str(tmp_path / "r.npz"),
          "--csv", str(tmp_path / "r.csv")])
    printed = capsys.readouterr()
    hidden_count = int(hidden.sum())
    assert f"depth signs: from BMM on 41 points, {hidden_count} missing positions at the model's reprojection" in printed.out
    assert "warning" not in printed.err  # trained on these very tracks, gaps included
    r = load_reconstruction(tmp_path / "r.npz")
    F, P = seq.mask.shape
    assert r["S"].shape == (F, P, 3) and r["rotations"].shape == (F, 3, 3) and r["reprojection_error"].shape == (F,)
    np.testing.assert_array_equal(r["S"][~hidden][:, :2], W[~hidden])  # observed points: the input, exactly
    assert np.isfinite(r["S"]).all() and np.isnan(r["W"][hidden]).all()
    R = r["rotations"]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    centroid = np.nanmean(np.where(hidden[..., None], np.nan, W), axis=1)
    np.testing.assert_allclose(r["centroid"], centroid)
    assert (r["reprojection_error"] > 0).all() and np.isfinite(r["reprojection_error"]).all()
    rows = list(csv.DictReader((tmp_path / "r.csv").open()))
    assert len(rows) == F * P and float(rows[1]["Z"]) == pytest.approx(r["S"][0, 1, 2])
    # no point is seen in every frame: BMM sees the missing ones at the model's reprojection
    assert str(r["frame_sign_rule"]) == "factorisation" and r["frame_signs"].shape == (F,)
    correlation = r["frame_sign_correlation"]
    assert correlation.shape == (F,) and np.isfinite(correlation).mean() > 0.9 and (np.abs(correlation) <= 1 + 1e-9).all()
    assert str(r["frame_signs_summary"]).startswith("depth signs: from BMM on 41 points")
    main(["reconstruct", str(tmp_path / "tracks.npz"), "--model", str(run), "--out", str(tmp_path / "none.npz"),
          "--frame-signs", "none"])
    unsigned = load_reconstruction(tmp_path / "none.npz")
    assert str(unsigned["frame_sign_rule"]) == "none" and (unsigned["frame_signs"] == 1).all()
    assert np.isnan(unsigned["frame_sign_correlation"]).all()
    main(["eval", str(run), "--no-plots", "--sequence", str(tmp_path / "tracks.npz")])  # no traceback, a row


def test_a_model_that_never_saw_a_missing_point_warns_on_tracks_with_gaps(tmp_path, capsys):
    _tracks_with_holes(tmp_path, nan=True)
    run = tmp_path / "run"
    train(TrainConfig(**{**TINY, "steps": 2, "sequence": "akhter_yoga"}, out_dir=str(run)), progress=False)
    main(["reconstruct", str(tmp_path / "tracks.npz"), "--model", str(run), "--out", str(tmp_path / "r.npz")])
    err = capsys.readouterr().err
    assert re.search(r"warning: 10\.\d% of this sequence's points are missing, but the model was trained on tracks "
                     r"with every point observed", err)
    main(["reconstruct", "akhter_yoga", "--model", str(run), "--out", str(tmp_path / "whole.npz")])
    assert "warning" not in capsys.readouterr().err
    main(["eval", str(run), "--no-plots", "--sequence", str(tmp_path / "tracks.npz")])
    assert "tracks: warning: 10." in capsys.readouterr().err
    hiding = tmp_path / "hiding"
    train(TrainConfig(**{**TINY, "steps": 2, "sequence": "akhter_yoga", "hide_points": 0.1}, out_dir=str(hiding)),
          progress=False)
    main(["reconstruct", str(tmp_path / "tracks.npz"), "--model", str(hiding), "--out", str(tmp_path / "h.npz")])
    assert "warning" not in capsys.readouterr().err  # trained with points hidden: it has seen gaps


def math_finite(x) -> bool:
    return x == x and abs(x) != float("inf")


def test_reconstruct_trains_first_without_a_model(tmp_path):
    seq, W, hidden = _tracks_with_holes(tmp_path, nan=True)
    short = tmp_path / "short.npz"
    np.savez(short, W=W[:20])  # shorter than a window: the window shrinks to fit
    out = tmp_path / "out" / "r.npz"
    done = cli("reconstruct", str(short), "--out", str(out), "--steps", "3", "--set", "width=32", "--set", "batch=4",
               "--quiet")
    assert done.returncode == 0, done.stderr
    assert load_reconstruction(out)["S"].shape == (20, seq.n_points, 3)
    trained = json.loads((tmp_path / "out" / "r_run" / "config.json").read_text())
    assert trained["window"] == 20
    defaults = asdict(TrainConfig())  # with no --config, the defaults that docs/results.md reports
    assert all(trained[k] == defaults[k] for k in ("n_basis", "dilation", "beta", "lr", "alpha", "use_gpa"))
    again = cli("reconstruct", str(short), "--out", str(out), "--steps", "3", "--quiet")
    assert again.returncode == 2 and "not empty" in again.stderr  # the run it trained is kept


def test_reconstruct_with_seeds_trains_one_model_each_and_combines_them(tmp_path):
    from nrsfm_models.seed_ensemble import combined_export

    out = tmp_path / "r.npz"
    done = cli("reconstruct", "akhter_pickup", "--out", str(out), "--steps", "3", "--set", "width=32", "--set", "batch=4",
               "--seeds", "0", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    runs = [tmp_path / "r_run" / f"seed{seed}" for seed in (0, 1)]
    assert [json.loads((run / "config.json").read_text())["seed"] for run in runs] == [0, 1]
    combined = load_reconstruction(out)
    assert combined["member_signs"].shape == (2, combined["S"].shape[0]) and str(combined["ensemble_rule"]) == "mean"
    assert "frames turned to the common sign" in done.stdout and "disagreement" in done.stdout
    # the same as reconstructing each run and combining the two files
    singles = []
    for run in runs:
        single = tmp_path / f"{run.name}.npz"
        assert cli("reconstruct", "akhter_pickup", "--model", str(run), "--out", str(single)).returncode == 0
        singles.append(load_reconstruction(single))
    np.testing.assert_allclose(combined["S"], combined_export(singles)["S"])
    again = cli("reconstruct", "akhter_pickup", "--model", *map(str, runs), "--out", str(tmp_path / "m.npz"))
    assert again.returncode == 0, again.stderr
    np.testing.assert_allclose(load_reconstruction(tmp_path / "m.npz")["S"], combined["S"])
    refused = cli("reconstruct", "akhter_pickup", "--model", str(runs[0]), "--seeds", "2", "--out", str(out))
    assert refused.returncode == 2 and "nothing to train" in refused.stderr
    repeated = cli("reconstruct", "akhter_pickup", "--seeds", "3", "3", "--out", str(tmp_path / "x.npz"))
    assert repeated.returncode == 2 and "must not repeat" in repeated.stderr


def test_reconstruct_with_finalists_keeps_the_one_whose_seeds_agree_best(tmp_path):
    from nrsfm_models import experiments
    from nrsfm_models.protocol import DEV_CANDIDATES
    from nrsfm_models.protocol_stability import FINALISTS

    out = tmp_path / "f.npz"
    done = cli("reconstruct", "akhter_pickup", "--out", str(out), "--steps", "3", "--set", "width=32", "--set",
               "batch=4", "--seeds", "0", "1", "--finalists", "--quiet")
    assert done.returncode == 0, done.stderr
    for finalist in FINALISTS:  # each finalist with each seed, its own keys under --set's
        for seed in (0, 1):
            config = json.loads((tmp_path / "f_run" / experiments._slug(finalist) / f"seed{seed}" / "config.json")
                                .read_text())
            assert config["beta"] == DEV_CANDIDATES[finalist]["beta"] and config["seed"] == seed
            assert config["width"] == 32
    printed = {name: float(line.split("disagreement ")[1].split()[0]) for name in FINALISTS
               for line in done.stdout.splitlines() if line.startswith(f"{name}: its seeds' disagreement")}
    chosen = str(load_reconstruction(out)["finalist"])
    if len(set(printed.values())) == len(FINALISTS):  # printed to 3 decimals: equal ones tie below that
        assert chosen == min(FINALISTS, key=printed.get)
    assert f"{chosen}: its seeds' disagreement" in done.stdout and "<- chosen" in done.stdout
    alone = cli("reconstruct", "akhter_pickup", "--out", str(tmp_path / "g.npz"), "--finalists", "--seeds", "0")
    assert alone.returncode == 2 and "at least two" in alone.stderr


def test_csv_and_json_tracks_with_missing_points(tmp_path):
    rng = np.random.default_rng(1)
    W = rng.normal(size=(6, 5, 2))
    mask = rng.random((6, 5)) > 0.2
    save_tracks_csv(tmp_path / "t.csv", W, mask)
    seq = load_tracks_csv(tmp_path / "t.csv")
    assert np.array_equal(seq.mask, mask) and np.array_equal(seq.W[mask], W[mask])
    (tmp_path / "nan.csv").write_text("frame,point,x,y\n0,0,1,2\n0,1,nan,3\n1,0,,\n1,1,4,5\n")
    seq = load_tracks_csv(tmp_path / "nan.csv")
    assert seq.mask.tolist() == [[True, False], [False, True]]
    entries = [{"kp_loc": W[f].T.tolist(), "kp_vis": mask[f].astype(float).tolist()} for f in range(6)]
    entries[2]["kp_loc"][0][1] = float("nan")
    (tmp_path / "t.json").write_text(json.dumps(entries))
    seq = load_sequence(tmp_path / "t.json")
    expected = mask.copy()
    expected[2, 1] = False  # its x is NaN
    assert np.array_equal(seq.mask, expected) and np.isfinite(seq.W).all()
    from nrsfm_models.data import Sequence

    with pytest.raises(DataError, match="no observed point"):
        Sequence("empty", np.full((2, 2, 2), np.nan), np.ones((2, 2)))


def test_akhter_bones_come_from_the_file():
    from nrsfm_models.plots import sequence_edges

    mat = load_sequence("akhter2008/drink.mat")
    assert len(mat.extras["edges"]) == 53  # the file's `list`, not a 40-edge spanning tree
    assert sequence_edges(load_sequence("akhter_drink")) == mat.extras["edges"]


def test_checkpoints_follow_the_step_and_time_intervals(tmp_path, monkeypatch):
    import nrsfm_models.training as training

    saved = []
    real = training.save_checkpoint
    monkeypatch.setattr(training, "save_checkpoint", lambda path, **kw: (saved.append(kw["step"]), real(path, **kw)))
    base = TrainConfig(**TINY, checkpoint_every=0, checkpoint_seconds=0, out_dir=str(tmp_path / "a"))
    train(base, progress=False)
    assert saved == [8]  # both intervals off: only the final one
    saved.clear()
    train(replace(base, checkpoint_every=3, out_dir=str(tmp_path / "b")), progress=False)
    assert saved == [3, 6, 8]
    saved.clear()
    train(replace(base, checkpoint_seconds=1e-9, out_dir=str(tmp_path / "c")), progress=False)
    assert saved == list(range(1, 9))  # every step is past a (tiny) time interval
    saved.clear()
    assert train(replace(base, out_dir=str(tmp_path / "d")), progress=False, max_seconds=1e-9) == {"stopped_at": 1}
    assert saved == [1] and not (tmp_path / "d" / "model.pt").exists()
