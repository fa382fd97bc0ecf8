"""nrsfm_models training infrastructure: configs, resume, distributed equivalence, evaluation, CLI."""
import csv
import json
import math
import os
import socket
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from nrsfm_models.config import TrainConfig, config_from_dict, load_config, parse_overrides
from nrsfm_models.data import Sequence, concat_windows, make_windows
from nrsfm_models.data.sequence import DataError
from nrsfm_models.evaluation import reconstruct_sequence
from nrsfm_models.models.batchnorm import GlobalBatchNorm1d
from nrsfm_models.models.onednn_linear import onednn_available
from nrsfm_models.progress import ProgressBar
from nrsfm_models.resources import list_configs, list_sequences, sequence_path
from nrsfm_models.training import draw_batch, hide_points, learning_rate, load_run, load_sequence, rotate_inplane, train
from helpers import needs_onednn, with_points_hidden

ROOT = Path(__file__).resolve().parents[1]  # on PYTHONPATH for the subprocesses
YOGA = "akhter_yoga"  # a bundled name (resources.py), as configs use
TINY = dict(sequence=YOGA, steps=8, batch=4, width=32, log_every=100, plots=False)


def losses(run_dir: Path) -> list:
    with (run_dir / "log.csv").open() as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def test_config_validation_and_files(tmp_path):
    with pytest.raises(ValueError, match="gpa_backward must be one of"):
        TrainConfig(gpa_backward="exact")
    with pytest.raises(ValueError, match="batch must be a positive integer"):
        TrainConfig(batch=0)
    with pytest.raises(ValueError, match="lr_milestones"):
        TrainConfig(lr_milestones=[1.5])
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['stepz'\]"):
        config_from_dict({"stepz": 3})
    (tmp_path / "bad.json").write_text("{steps: 3")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_config(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_config(tmp_path / "missing.json")
    assert parse_overrides(["steps=5", "use_gpa=false", "sequence=a.npz", "lr_milestones=[0.5]"]) == \
        {"steps": 5, "use_gpa": False, "sequence": "a.npz", "lr_milestones": [0.5]}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["steps"])
    with pytest.raises(ValueError, match="dilation must be a positive integer"):
        TrainConfig(dilation=0)


def test_a_saved_run_keeps_the_value_of_keys_newer_than_it(tmp_path, monkeypatch):
    # A run saved before `dilation` existed trained on consecutive frames; loading its
    # config.json must say so even when the default has moved on. Here the value before the
    # key (2) differs from today's default (1), so the test sees which one was taken.
    import nrsfm_models.config as config

    assert config.ADDED_LATER["dilation"] == 1
    assert config.ADDED_LATER["hide_points"] == 0.0  # every run before it hid nothing
    assert config.ADDED_LATER["linear_backend"] == "aten"  # every run before it multiplied in torch's BLAS
    assert config.ADDED_LATER["temporal_weight"] == 0.0  # every run before it had no temporal term
    assert config.ADDED_LATER["nuclear_over"] == "window"  # every run before it aligned each window on its own
    monkeypatch.setattr(config, "ADDED_LATER", {"dilation": 2})
    old = {k: v for k, v in asdict(TrainConfig()).items() if k != "dilation"}
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert load_config(tmp_path / "config.json", saved_run=True).dilation == 2
    assert load_config(tmp_path / "config.json").dilation == TrainConfig().dilation  # a hand-written config: defaults


def test_dilated_windows_train_and_reconstruct(tmp_path):
    result = train(TrainConfig(**TINY, window=16, stride=8, dilation=3, out_dir=str(tmp_path / "run")), progress=False)
    assert math.isfinite(result["akhter_error"])
    cfg, model = load_run(tmp_path / "run")
    assert cfg.dilation == 3
    seq = load_sequence(YOGA)
    recon = reconstruct_sequence(model, seq, 16, dilation=3)
    assert recon["residue_signs"].shape == (3,) and recon["pred"].shape == (seq.n_frames, seq.n_points, 3)


def test_learning_rate_steps_down_at_the_milestones():
    cfg = TrainConfig(steps=100, lr=1.0, lr_milestones=[0.5, 0.8], lr_gamma=0.1)
    assert [learning_rate(cfg, s) for s in (1, 50, 51, 80, 81, 100)] == pytest.approx([1, 1, 0.1, 0.1, 0.01, 0.01])


def test_inplane_rotation_keeps_distances_and_masked_zeros():
    W = torch.randn(2, 5, 7, 2)
    W[0, 0, 3] = 0
    angles = torch.rand(2, 5)
    rotated = rotate_inplane(W, angles)
    torch.testing.assert_close(rotated.norm(dim=-1), W.norm(dim=-1))
    assert rotated[0, 0, 3].abs().sum() == 0
    torch.testing.assert_close(rotate_inplane(rotated, -angles), W)


def test_global_batchnorm_is_plain_batchnorm_in_one_process():
    torch.manual_seed(0)
    ours, plain = GlobalBatchNorm1d(6), torch.nn.BatchNorm1d(6)
    plain.load_state_dict(ours.state_dict())
    x = torch.randn(10, 6)
    torch.testing.assert_close(ours(x), plain(x), rtol=0, atol=0)
    torch.testing.assert_close(ours.running_var, plain.running_var, rtol=0, atol=0)


@pytest.mark.parametrize("linear_backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, linear_backend):
    cfg = TrainConfig(**TINY, checkpoint_every=3, use_canonicalization=True, augment_inplane=0.39, hide_points=0.2,
                      lr_milestones=[0.5], linear_backend=linear_backend, out_dir=str(tmp_path / "whole"))
    whole = train(cfg, progress=False)
    split = replace(cfg, out_dir=str(tmp_path / "split"))
    assert train(split, progress=False, until=5) == {"stopped_at": 5}
    assert len(losses(tmp_path / "split")) == 5
    resumed = train(split, progress=False, resume=True)
    assert losses(tmp_path / "split") == losses(tmp_path / "whole")  # bit-exact, every step
    assert resumed["mpjpe_best_flip"] == whole["mpjpe_best_flip"]
    a = torch.load(tmp_path / "whole" / "model.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match=r"differs from the checkpoint's in \['lr'\]"):
        train(replace(split, lr=0.5), progress=False, resume=True)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(replace(cfg, out_dir=str(tmp_path / "none")), progress=False, resume=True)


def test_a_run_resumed_from_a_log_without_a_newer_column_keeps_its_columns(tmp_path):
    cfg = TrainConfig(**TINY, checkpoint_every=3, temporal_weight=0.5, out_dir=str(tmp_path / "run"))
    assert train(cfg, progress=False, until=3) == {"stopped_at": 3}
    log = tmp_path / "run" / "log.csv"
    with log.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert all(float(r["temporal"]) > 0 for r in rows)
    old_columns = [c for c in rows[0] if c != "temporal"]  # as a log written before the column existed
    with log.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=old_columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    train(cfg, progress=False, resume=True)
    with log.open(newline="") as f:
        reader = csv.reader(f)
        header, body = next(reader), list(reader)
    assert header == old_columns and len(body) == TINY["steps"] and all(len(r) == len(header) for r in body)


def test_training_reads_no_uninitialised_memory_so_skipping_the_nan_fill_changes_nothing(tmp_path, monkeypatch):
    import nrsfm_models.training as training

    cfg = TrainConfig(**TINY, use_canonicalization=True, augment_inplane=0.39, hide_points=0.2,
                      out_dir=str(tmp_path / "unfilled"))
    before = torch.utils.deterministic.fill_uninitialized_memory
    unfilled = train(cfg, progress=False)
    assert torch.utils.deterministic.fill_uninitialized_memory == before  # restored
    monkeypatch.setattr(training, "FILL_UNINITIALIZED_MEMORY", True)  # every new tensor starts as NaN
    filled = train(replace(cfg, out_dir=str(tmp_path / "filled")), progress=False)
    assert losses(tmp_path / "filled") == losses(tmp_path / "unfilled")  # bit-exact, every step
    assert filled["mpjpe_best_flip"] == unfilled["mpjpe_best_flip"]
    a = torch.load(tmp_path / "filled" / "model.pt", weights_only=True)
    b = torch.load(tmp_path / "unfilled" / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_training_step_benchmark_runs_and_its_variants_take_one_trajectory(tmp_path):
    out = tmp_path / "step.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "training_step.py"), "--sequence", YOGA, "--rounds", "1",
                    "--steps-per-round", "2", "--no-write", "--json", str(out)], check=True, capture_output=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    results = json.loads(out.read_text())["results"]
    assert len(results) == 3 and all(r["steps"] == 3 for r in results.values())
    assert len({r["last_loss"] for r in results.values()}) == 1


def test_the_matrix_product_benchmark_finds_the_products_of_a_real_step(tmp_path):
    out = tmp_path / "gemm.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "training_gemm.py"), "--sequence", YOGA, "--steps", "1",
                    "--rounds", "1", "--no-write", "--json", str(out)], check=True, capture_output=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    r = json.loads(out.read_text())["results"]
    # every Linear of the network runs forward and backward: dozens of products, about 5 GFLOP
    assert r["products_per_step"]["aten::addmm"] >= 30 and r["products_per_step"]["aten::mm"] >= 30
    assert 1.0 < r["products_gflop_per_step"] < 20.0 and 0.0 < r["products_ms"] <= 1.5 * r["step_ms"]
    assert r["square_gflops"] > 0 and r["run_3000_steps_products_s"] == pytest.approx(3 * r["products_ms"])
    assert r["top_shapes"] and sum(s["share_of_flops"] for s in r["top_shapes"]) <= 1.0 + 1e-9
    if onednn_available():  # the same products timed in the other library
        assert all(r["square"][key] > 0 for key in ("mm_gflops", "onednn_gflops", "onednn_converted_gflops"))
        assert all(v["ms_per_step"] > 0 for v in r["interleaved"].values())


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    cfg = TrainConfig(**TINY, out_dir=str(tmp_path / "run"))
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        train(cfg, progress=False, resume=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_follow_the_one_process_trajectory(tmp_path):
    """torchrun, 2 CPU processes with gloo and half the batch each, against 1 process with the
    whole batch. Batch-norm statistics span both ranks, so step 1 agrees to float rounding and
    the trajectory stays within what float32 rounding (amplified by Adam) moves it: the same
    spread as running the single process with a different thread count."""
    overrides = ["steps=8", "batch=4", "width=32", "log_every=100", "plots=false", f"sequence={YOGA}",
                 "use_canonicalization=true", "augment_inplane=0.3"]
    single = replace(TrainConfig(), **parse_overrides(overrides), out_dir=str(tmp_path / "one"))
    train(single, progress=False)
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "nrsfm_models", "train", "--quiet",
           *[a for o in overrides for a in ("--set", o)], "--set", f"out_dir={tmp_path / 'two'}"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    one, two = losses(tmp_path / "one"), losses(tmp_path / "two")
    assert len(one) == len(two) == 8
    assert two[0] == pytest.approx(one[0], rel=1e-6)
    np.testing.assert_allclose(two, one, rtol=3e-3)
    assert json.loads((tmp_path / "two" / "config.json").read_text())["batch"] == 4


def test_batch_must_split_evenly_over_processes():
    from nrsfm_models.distributed import Context

    assert Context(rank=1, world=2).shard(8) == slice(4, 8)
    with pytest.raises(ValueError, match=r"batch \(5\) must be divisible by the number of processes \(2\)"):
        Context(rank=0, world=2).shard(5)


@pytest.mark.parametrize("overlap", [True, False])
def test_sequence_reconstruction_scores_every_frame_once(overlap):
    from nrsfm_models import stitching
    from nrsfm_models.data import windows_at

    rng = np.random.default_rng(0)
    S = rng.normal(size=(45, 6, 3))
    seq = Sequence("toy", S[..., :2].copy(), np.ones((45, 6), bool), S)

    class Oracle(torch.nn.Module):  # returns the windows' own ground truth, in order
        def forward(self, W, mask, with_gpa=None):
            return {"camera_shape": torch.cat([W, self.depth], -1)}

    oracle = Oracle()
    starts = stitching.window_starts(45, 16, 8 if overlap else 16)
    oracle.depth = windows_at(seq, 16, starts).S[..., 2:]
    recon = reconstruct_sequence(oracle, seq, 16, overlap=overlap)
    assert recon["pred"].shape == (45, 6, 3)
    torch.testing.assert_close(recon["pred"], recon["gt"])
    unscaled = recon["gt"].double() * recon["scale"][:, None, None].double()
    centred = S - S.mean(1, keepdims=True)
    np.testing.assert_allclose(unscaled.numpy(), centred, atol=1e-5)


def test_a_window_longer_than_the_sequence_is_shortened_to_it():
    rng = np.random.default_rng(1)
    S = rng.normal(size=(12, 6, 3))
    seq = Sequence("short", S[..., :2].copy(), np.ones((12, 6), bool), S)
    seen = []

    class Oracle(torch.nn.Module):
        def forward(self, W, mask, with_gpa=None):
            seen.append(tuple(W.shape))
            return {"camera_shape": torch.cat([W, torch.zeros_like(W[..., :1])], -1)}

    recon = reconstruct_sequence(Oracle(), seq, 32, frame_signs="none")
    assert seen == [(1, 12, 6, 2)] and recon["pred"].shape == (12, 6, 3)


def test_windows_of_different_point_counts_cannot_train_together():
    a = Sequence("a", np.zeros((40, 5, 2)), np.ones((40, 5), bool))
    b = Sequence("b", np.zeros((40, 6, 2)), np.ones((40, 6), bool))
    with pytest.raises(DataError, match="one number of points"):
        concat_windows([make_windows(a, 32), make_windows(b, 32)])


def test_multi_sequence_training_reports_each_sequence(tmp_path):
    stretch = "akhter_stretch"
    result = train(TrainConfig(**{**TINY, "steps": 3, "sequence": [YOGA, stretch]}, out_dir=str(tmp_path)), progress=False)
    assert set(result["per_sequence"]) == {"akhter_yoga", "akhter_stretch", "mean"}
    assert result["mpjpe_best_flip"] == pytest.approx(np.mean(
        [result["per_sequence"][k]["mpjpe_best_flip"] for k in ("akhter_yoga", "akhter_stretch")]))
    assert set(result["reference"]) == {"akhter_yoga", "akhter_stretch"}


def test_eval_cli_scores_a_run_and_rejects_a_wrong_keypoint_count(tmp_path, capsys):
    from nrsfm_models.cli import main

    train(TrainConfig(**{**TINY, "steps": 3}, out_dir=str(tmp_path / "run")), progress=False)
    main(["eval", str(tmp_path / "run"), "--no-plots"])
    table = capsys.readouterr().out
    assert "akhter_yoga" in table and "MPJPE (best flip)" in table
    saved = json.loads((tmp_path / "run" / "eval_metrics.json").read_text())
    assert saved["per_sequence"]["akhter_yoga"]["mpjpe_best_flip"] == \
        json.loads((tmp_path / "run" / "metrics.json").read_text())["mpjpe_best_flip"]
    with pytest.raises(ValueError, match=r"keypoints must have shape \(N, 41, 2\)"):
        main(["eval", str(tmp_path / "run"), "--no-plots", "--sequence", "akhter_dance"])
    cfg, model = load_run(tmp_path / "run")
    assert cfg.steps == 3 and model.predictor.n_points == 41
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        load_run(tmp_path)


def test_progress_bar_prints_plain_lines_when_not_a_terminal():
    import io

    stream = io.StringIO()
    bar = ProgressBar(10, every=5, stream=stream)
    for step in range(1, 11):
        bar.update(step, loss=1.0 / step)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("[############............] 5/10  loss 0.2000")
    assert "10/10" in lines[1]


def test_training_stops_with_a_clear_error_when_the_loss_diverges(tmp_path):
    with pytest.raises(FloatingPointError, match="training diverged"):
        train(TrainConfig(**{**TINY, "lr": 1e30}, out_dir=str(tmp_path)), progress=False)


@pytest.mark.parametrize("name", list_configs())
def test_shipped_configs_load_and_name_bundled_data(name):
    cfg = load_config(name)
    assert all(sequence_path(p).is_file() for p in cfg.sequence_paths())
    assert all(p in list_sequences() for p in cfg.sequence_paths())  # bundled names: they work from any folder


def test_experiments_base_is_the_training_defaults():
    # every fixed experiment trains what `nrsfm train` trains with no flags, unless it says otherwise
    from nrsfm_models.experiments import BASE

    base, defaults = asdict(BASE), asdict(TrainConfig())
    assert {k for k in base if base[k] != defaults[k]} == {"log_every"}


def test_the_shipped_akhter_config_is_the_tuned_one_the_docs_describe():
    tuned = load_config("akhter")
    assert (tuned.n_basis, tuned.beta, tuned.window, tuned.steps) == (10, 1.0, 32, 3000)


def test_results_block_is_replaced_and_the_analysis_kept():
    from nrsfm_models.experiments import END, START, replace_generated_block

    text = replace_generated_block("# Results\n\nintro\n", "table 1")
    assert text.startswith("# Results\n\nintro\n") and f"{START}\ntable 1\n{END}" in text
    again = replace_generated_block(text + "\nanalysis\n", "table 2")
    assert "table 1" not in again and "table 2" in again and again.endswith("analysis\n")


def test_run_all_tallies_what_each_run_cost_and_whether_it_was_trained_now(monkeypatch, tmp_path):
    from nrsfm_models import experiments as e

    done = {str(tmp_path / "a"): 100.0}  # a finished run read back; b trains now
    monkeypatch.setattr(e, "run", lambda overrides, seq, steps, out, progress, reuse: {
        "train_seconds": done.get(str(out), 200.0), "reused": str(out) in done})
    monkeypatch.setattr(e, "RUNS_SEEN", {})
    jobs = [({}, "s", 5, tmp_path / "a"), ({}, "s", 5, tmp_path / "b")]
    e.run_all(jobs, workers=1, reuse=True)
    done[str(tmp_path / "b")] = 200.0
    e.run_all(jobs, workers=1, reuse=True)  # b read back the second time: still trained by this invocation
    assert e.RUNS_SEEN == {str((tmp_path / "a").resolve()): (100.0, False), str((tmp_path / "b").resolve()): (200.0, True)}
    text = e.runs_cost(e.RUNS_SEEN, workers=2)
    assert "2 runs, 1 of them trained by this invocation and 1 read back" in text
    assert "add up to 5 min, about 2 min at 2 at a time" in text and "too low" not in text  # 300 s in all
    e.RUNS_SEEN[str(tmp_path / "old")] = (None, False)  # a run saved before train_seconds existed
    text = e.runs_cost(e.RUNS_SEEN, workers=2)
    assert "add up to 5 min" in text and "1 of the runs recorded no training time" in text and "too low" in text


def test_result_tables_are_well_formed_markdown():
    from nrsfm_models import experiments as e

    fake = {"mpjpe_best_flip": 0.1, "stress": 0.05, "akhter_error": 0.15, "e3d_orthogonal": 0.1, "train_seconds": 3.0,
            "reference": {"x": {"akhter_recon_akhter_error": 0.3, "akhter_recon_e3d_orthogonal": 0.2}}}
    tables = [e.ablation_table([fake] * (len(e.ABLATION_SEQUENCES) * len(e.ABLATIONS)), 10, 2),
              e.accuracy_table([fake] * (2 * len(e.AKHTER)), 10, 2, e.ACCURACY_WINDOWS,
                               {name: {"akhter_error": 0.05} for name in e.AKHTER})]
    for text in tables:
        rows = [line for line in text.splitlines() if line.startswith("|")]
        widths = {line.count("|") for line in rows}  # a stray "|" in a row name would split a cell
        assert len(widths) == 1, widths
    # 0.15 beats the published BMM on pickup (0.1731) and dance (0.1864) only, the measured 0.05 nowhere
    assert tables[1].count("| yes/no |") == 2 and tables[1].count("| no/no |") == 3


def test_unseen_table_has_one_row_per_held_out_sequence_and_the_ratios():
    from nrsfm_models import experiments as e

    seen = {"mpjpe_best_flip": 0.1, "akhter_error": 0.2, "e3d_flip": 0.1}
    held = {"mpjpe_best_flip": 0.15, "akhter_error": 0.3}  # no e3D: reported as n/a, not as a ratio
    rows = [(name, seen, held) for group in e.UNSEEN_GROUPS for name in group]
    text = e.unseen_table(rows, 10, 2, e.ACCURACY_WINDOWS)
    table = [line for line in text.splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in table}) == 1
    assert len(table) == 2 + sum(len(g) for g in e.UNSEEN_GROUPS)
    assert table[2].startswith("| akhter_pickup | 0.1000 | 0.1500 | 1.50 | 0.2000 | 0.3000 | 1.50 | 0.1000 | n/a | n/a |")


def test_unseen_table_over_seeds_gives_mean_and_spread_and_the_ratio_of_the_means():
    from nrsfm_models import experiments as e

    seen = [{"mpjpe_best_flip": v, "akhter_error": v, "e3d_flip": v} for v in (0.1, 0.3)]
    held = [{"mpjpe_best_flip": v, "akhter_error": v} for v in (0.3, 0.5)]
    rows = [(name, seen, held) for group in e.UNSEEN_GROUPS for name in group]
    text = e.unseen_table(rows, 10, 2, e.ACCURACY_WINDOWS, seeds=(0, 1))
    assert "seeds 0, 1 (mean ± std)" in text
    table = [line for line in text.splitlines() if line.startswith("|")]
    assert table[2].startswith("| akhter_pickup | 0.2000 ± 0.1414 | 0.4000 ± 0.1414 | 2.00 |")
    assert table[2].endswith("| 0.2000 ± 0.1414 | n/a | n/a |")


def test_the_budget_line_states_the_overrides_the_runs_trained_with():
    from nrsfm_models import experiments as e

    line = e._budget(3000, 2, {**e.DEFAULT_WINDOWS, "beta": 3.0, "n_basis": 7})
    assert "K = 7" in line and "beta 3.0 on" in line
    assert f"beta {e.BASE.beta} on" in e._budget(3000, 2, e.DEFAULT_WINDOWS)


def test_unseen_trains_every_model_once_per_seed_with_seed_0_where_it_always_was(monkeypatch, tmp_path):
    from nrsfm_models import experiments as e

    trained = []
    monkeypatch.setattr(e, "run_all", lambda jobs, workers, reuse=False: trained.extend(jobs) or [])
    scored_with = set()
    monkeypatch.setattr(e, "score_run", lambda folder, sequence, depth_spread: scored_with.add(depth_spread)
                        or {"akhter_error": 0.1})
    combined_from = []
    monkeypatch.setattr(e, "score_combined", lambda folders, sequence, depth_spread: combined_from.append(folders)
                        or {"akhter_error": 0.05})
    text = e.unseen(10, str(tmp_path), seeds=(0, 2))
    assert "Depth magnitude" not in text
    assert scored_with == {"none"}  # the evaluation's default
    # the seeds combined: one row per held-out sequence, each from the same model of every seed
    assert "| akhter_pickup | 0.0500 | 0.0500 | 1.00 |" in text
    assert combined_from[0] == [tmp_path / "akhter_pickup" / "all", tmp_path / "akhter_pickup" / "seed2" / "all"]
    per_seed = sum(len(g) + 1 for g in e.UNSEEN_GROUPS)
    assert len(trained) == 2 * per_seed
    assert {job[0]["seed"] for job in trained[:per_seed]} == {0} and {job[0]["seed"] for job in trained[per_seed:]} == {2}
    assert trained[0][3] == tmp_path / "akhter_pickup" / "all"
    assert trained[per_seed][3] == tmp_path / "akhter_pickup" / "seed2" / "all"
    assert len({job[3] for job in trained}) == len(trained)  # no two runs share a folder
    trained.clear()
    one_seed = e.unseen(10, str(tmp_path), seeds=(0,), depth_spread="sequence")
    assert "`--depth-spread sequence`" in one_seed and "combined" not in one_seed  # nothing to combine
    assert scored_with == {"none", "sequence"}


def test_only_sequences_with_one_point_layout_are_grouped_for_the_unseen_setting(tmp_path):
    """Same number of points is not the same skeleton: stretch has pickup's and yoga's markers
    in another order, so its group trains and scores a reordered copy; every member of a group,
    as the group sees it, must share the first member's layout."""
    from nrsfm_models import experiments as e
    from nrsfm_models.data.correspondence import SAME_LAYOUT_CORRELATION, layout_correlation

    for group in e.UNSEEN_GROUPS:
        seen = [load_sequence(e.unseen_member(name, tmp_path)).S for name in group]
        for name, S in zip(group[1:], seen[1:]):
            assert layout_correlation(seen[0], S) > SAME_LAYOUT_CORRELATION, (group[0], name)
    assert e.unseen_member("akhter_pickup", tmp_path) == "akhter_pickup"  # already in the group's order
    copy = load_sequence(e.unseen_member("akhter_stretch", tmp_path))
    assert copy.name == "akhter_stretch_reordered"
    assert layout_correlation(load_sequence("akhter_yoga").S, load_sequence("akhter_stretch").S) < 0.5


def test_hidden_points_leave_windows_normalised_as_windows_with_those_gaps_would_be():
    from nrsfm_models.data import windows_at

    seq = load_sequence(YOGA)
    seq = with_points_hidden(seq, np.s_[::3, 5])  # a gap in the data stays a gap
    windows = windows_at(seq, 16, [0, 50, 200])
    W, mask = hide_points(windows.W, windows.mask, 0.3, torch.Generator().manual_seed(0))
    assert (mask <= windows.mask).all() and abs(float(1 - mask.sum() / windows.mask.sum()) - 0.3) < 0.05
    # the same windows cut from the sequence with those points missing
    for i, start in enumerate([0, 50, 200]):
        gappy = Sequence("gappy", seq.W[start:start + 16], mask[i].bool().numpy(), None)
        again = windows_at(gappy, 16, [0])
        torch.testing.assert_close(W[i] * mask[i, ..., None], again.W[0], rtol=0, atol=1e-5)


def test_hiding_no_points_draws_nothing_so_earlier_runs_stay_bit_identical():
    cfg = TrainConfig(**TINY)
    windows = make_windows(load_sequence(YOGA), cfg.window, cfg.stride)
    a, b = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    batch = draw_batch(windows, cfg, a, 0)
    torch.randint(len(windows), (cfg.batch,), generator=b)
    assert torch.equal(a.get_state(), b.get_state())
    assert bool(batch["mask"].all())  # yoga has every point: none was hidden
