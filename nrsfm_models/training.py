"""The training loop: seeded and deterministic on CPU, resumable, and the same in one process and
under ``torchrun`` (distributed.py).

A run folder holds ``config.json`` (the full configuration), ``log.csv`` (one row per step),
``eval.csv`` (metrics every ``eval_every`` steps), ``checkpoint.pt`` (to resume), ``model.pt``
(the final weights), ``metrics.json`` and the PNG plots.
"""
from __future__ import annotations

import csv
import io
import math
import sys
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path
from typing import Optional

import torch

from . import atomic, distributed
from .checkpoint import load_checkpoint, load_weights, restore, save_checkpoint
from .config import TrainConfig, save_config, saved_run_values
from .data import concat_windows, fitting_dilation, make_windows
from .data.tracks import load_sequence
from .errors import CheckpointError, ConfigError, Interrupted, NotARunFolder, RunFolderError
from .evaluation import evaluate, reconstruct_sequence, report
from .losses import nrsfm_loss
from .models import NRSfMNet, onednn_linear
from .models.basis_init import classical_shape_model, set_shape_model
from .models.canonical import random_rotations
from .progress import ProgressBar
from .stopping import StopSignals

LOG_COLUMNS = ("step", "loss", "reprojection", "nuclear", "canonicalization", "mean_shape", "temporal", "lr",
               "seconds")
# What a run writes (besides *.png): --overwrite removes exactly these, and nothing else.
RESUME_FREE = frozenset({"log_every", "checkpoint_every", "checkpoint_seconds", "plots", "eval_every", "extras"})
RUN_FILES = ("config.json", "log.csv", "eval.csv", "checkpoint.pt", "model.pt", "metrics.json", "eval_metrics.json")


def build_model(cfg: TrainConfig, n_points: int) -> NRSfMNet:
    return NRSfMNet(n_points, n_basis=cfg.n_basis, use_context=cfg.use_context, use_gpa=cfg.use_gpa,
                    all_one_series=cfg.all_one_series, gpa_backward=cfg.gpa_backward, width=cfg.width,
                    use_canonicalization=cfg.use_canonicalization, linear_backend=cfg.linear_backend,
                    gpa_over=cfg.nuclear_over)


def load_model(cfg: TrainConfig, path, n_points: int) -> NRSfMNet:
    model = build_model(_buildable_here(cfg, path), n_points)
    model.load_state_dict(load_weights(path))
    return model


def load_run(run_dir) -> tuple:
    """(config, model) of a finished or checkpointed run folder."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise NotARunFolder(f"{run_dir} is not a run folder: no config.json")
    from .config import load_config

    cfg = load_config(config_path, saved_run=True)
    weights = run_dir / "model.pt" if (run_dir / "model.pt").is_file() else run_dir / "checkpoint.pt"
    state = load_weights(weights)
    n_points = state["predictor.shape_basis.bias"].numel() // 3
    model = build_model(_buildable_here(cfg, run_dir), n_points)
    model.load_state_dict(state)
    return cfg, model


def _buildable_here(cfg: TrainConfig, where, doing: str = "evaluating") -> TrainConfig:
    """linear_backend "onednn" where torch has no oneDNN becomes "aten", with a warning: the
    weights are the same and only the float32 rounding differs, as on another CPU, so neither a
    finished run nor the default configuration should be refused for it."""
    if onednn_linear.backend_here(cfg.linear_backend) != cfg.linear_backend:
        warnings.warn(f"{where}: linear_backend 'onednn', which this torch lacks; {doing} with "
                      "'aten' (the same weights; float32 rounding differs)", stacklevel=3)
        return replace(cfg, linear_backend="aten")
    return cfg


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Multistep decay (C3DPO's schedule): lr * gamma^(milestones passed). Stateless, so resuming
    needs no scheduler state."""
    passed = sum(step > math.ceil(m * cfg.steps) for m in cfg.lr_milestones)
    return cfg.lr * cfg.lr_gamma**passed


def rotate_inplane(W: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """C3DPO's augmentation: each frame's 2-D points (..., F, P, 2) rotated in the image plane. An
    in-plane rotation of an orthographic view is another orthographic view of the same shape."""
    c, s = torch.cos(angles)[..., None], torch.sin(angles)[..., None]
    x, y = W[..., 0], W[..., 1]
    return torch.stack((c * x - s * y, s * x + c * y), -1)


def hide_points(W: torch.Tensor, mask: torch.Tensor, probability: float, generator: torch.Generator) -> tuple:
    """(W, mask) of (N, F, P, 2) windows with each visible point hidden with ``probability``,
    and the windows normalised again over the points left (each frame centred on its visible
    centroid, each window's visible RMS 1: data/windows.py), as a window with those gaps in
    the data would be."""
    mask = mask * (torch.rand(mask.shape, generator=generator, dtype=mask.dtype) >= probability)
    m = mask[..., None]
    centred = (W - (W * m).sum(-2, keepdim=True) / m.sum(-2, keepdim=True).clamp_min(1.0)) * m
    rms = ((centred ** 2).sum((-3, -2, -1)) / mask.sum((-2, -1)).clamp_min(1.0)).sqrt()
    return centred / torch.where(rms > 0, rms, torch.ones_like(rms))[:, None, None, None], mask


def draw_batch(windows, cfg: TrainConfig, generator: torch.Generator, n_rotations: int) -> dict:
    """Every random number of one step, for the whole global batch, from one generator: the
    window indices, the hidden points, the augmentation angles and the canonicalisation
    rotations. Every rank draws the same and keeps its own slice."""
    idx = torch.randint(len(windows), (cfg.batch,), generator=generator)
    W, mask = windows.W[idx], windows.mask[idx]
    if cfg.hide_points > 0:  # drawn only when on, so runs without it stay bit-identical
        W, mask = hide_points(W, mask, cfg.hide_points, generator)
    if cfg.augment_inplane > 0:
        angles = (torch.rand(W.shape[:2], generator=generator, dtype=W.dtype) * 2 - 1) * cfg.augment_inplane
        W = rotate_inplane(W, angles)
    rotations = None
    if cfg.use_canonicalization:
        rotations = random_rotations(cfg.batch * cfg.window, n_rotations, generator)
        rotations = rotations.view(cfg.batch, cfg.window, n_rotations, 3, 3)
    return {"W": W, "mask": mask, "rotations": rotations}


def optimisation_step(net, optimizer, cfg: TrainConfig, W: torch.Tensor, mask: torch.Tensor, rotations,
                      step: int) -> dict:
    """One step of training on a batch: the loss terms (tensors) after the optimiser's update."""
    try:
        terms = nrsfm_loss(net(W, mask, canonical_rotations=rotations), W, mask, cfg.alpha, cfg.beta,
                           cfg.use_nuclear, cfg.mean_loss_weight, cfg.nuclear_scale_free, cfg.temporal_weight)
    except torch.linalg.LinAlgError as exc:  # the nuclear norm's SVD meets non-finite shapes
        raise FloatingPointError(f"training diverged: non-finite shapes at step {step} ({exc})") from exc
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    optimizer.step()
    return terms


def _device(cfg: TrainConfig, ctx: distributed.Context) -> torch.device:
    if ctx.world > 1:
        return ctx.device
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device is 'cuda' but this PyTorch sees no CUDA device (use device=cpu or auto)")
    return torch.device(cfg.device)


def check_run_folder(out_dir: Path, resume: bool, overwrite: bool) -> None:
    """A non-empty run folder is only used to resume it, or replaced when asked: training into
    it by mistake would otherwise destroy its logs and checkpoint."""
    if resume and overwrite:
        raise RunFolderError("--resume and --overwrite exclude each other")
    if out_dir.exists() and not out_dir.is_dir():
        raise RunFolderError(f"run folder {out_dir} is a file")
    busy = out_dir.is_dir() and any(out_dir.iterdir())
    if busy and not resume and not overwrite:
        raise RunFolderError(f"run folder {out_dir} is not empty: continue it with --resume, replace it with "
                             "--overwrite, or choose another out_dir")


def clear_run_folder(out_dir: Path) -> None:
    for name in RUN_FILES:
        (out_dir / name).unlink(missing_ok=True)
    for png in out_dir.glob("*.png"):
        png.unlink()


# Deterministic mode also fills every new tensor with NaN, a debugging aid that catches reads of
# uninitialised memory. Training reads none (with it on, the trajectory is bit-identical:
# tests/test_nrsfm_training.py), and on one CPU thread it costs 2-5 % of a step
# (benchmarks/training_step.py).
FILL_UNINITIALIZED_MEMORY = False


def train(cfg: TrainConfig, progress: bool = True, resume: bool = False, until: Optional[int] = None,
          overwrite: bool = False, max_seconds: Optional[float] = None) -> dict:
    """Trains ``cfg``; returns the final metrics (on rank 0; {} on the other ranks).

    ``resume`` continues from ``out_dir/checkpoint.pt``: the continued run reproduces the
    uninterrupted one exactly on CPU. ``until`` stops after that step, and ``max_seconds``
    after the step that passes that much training time, as an interruption would (with a
    checkpoint; the result is then ``{"stopped_at": step}``). A non-empty ``out_dir`` needs
    ``resume`` or ``overwrite``. SIGINT/SIGTERM write a checkpoint and raise Interrupted."""
    if until is not None and (not isinstance(until, int) or until < 1):
        raise ConfigError(f"until must be a step >= 1 (got {until!r})")
    if max_seconds is not None and not max_seconds > 0:
        raise ConfigError(f"max_seconds must be > 0 (got {max_seconds!r})")
    ctx = distributed.setup()
    deterministic = torch.are_deterministic_algorithms_enabled()
    filling = torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True)
    torch.utils.deterministic.fill_uninitialized_memory = FILL_UNINITIALIZED_MEMORY
    try:
        with StopSignals() as stop:
            return _train(cfg, ctx, progress, resume, until, overwrite, max_seconds, stop)
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.utils.deterministic.fill_uninitialized_memory = filling
        distributed.teardown(ctx)


def _train(cfg: TrainConfig, ctx: distributed.Context, progress: bool, resume: bool, until: Optional[int],
           overwrite: bool, max_seconds: Optional[float], stop: StopSignals) -> dict:
    out_dir = Path(cfg.out_dir)
    check_run_folder(out_dir, resume, overwrite)
    device = _device(cfg, ctx)
    cfg = _buildable_here(cfg, out_dir, doing="training")  # the run's config.json records what it trained with
    local = ctx.shard(cfg.batch)
    if cfg.nuclear_over == "batch" and ctx.world > 1:  # each process would align only its share
        raise ConfigError(f"nuclear_over='batch' aligns the whole batch in one GPA and cannot be split over "
                          f"{ctx.world} processes; train in one process or use nuclear_over='window'")
    sequences = [load_sequence(p) for p in cfg.sequence_paths()]
    windows = concat_windows([make_windows(s, cfg.window, cfg.stride, dilation=fitting_dilation(s.n_frames, cfg.window, cfg.dilation))
                              for s in sequences])
    torch.manual_seed(cfg.seed)
    model = build_model(cfg, windows.W.shape[2])
    if cfg.basis_init == "bmm" and not resume:  # a resumed run restores the basis it trained
        set_shape_model(model.predictor.shape_basis, *classical_shape_model(sequences, cfg.n_basis))
    model = model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    n_rotations = model.canonicalization.n_rotations if model.canonicalization is not None else 0
    first, elapsed_before = 1, 0.0
    if resume:
        state, wanted = load_checkpoint(out_dir / "checkpoint.pt"), asdict(cfg)
        # how often to checkpoint or log does not change the trajectory; a key newer than the
        # checkpoint must hold the value the checkpoint ran with (config.ADDED_LATER)
        saved = saved_run_values(state["config"])
        changed = sorted(k for k in saved if k not in RESUME_FREE and saved[k] != wanted.get(k))
        if changed:
            raise CheckpointError(f"resume: the configuration differs from the checkpoint's in {changed}")
        restore(state, model=model, optimizer=optimizer, generator=generator)
        first, elapsed_before = state["step"] + 1, state["elapsed"]
    ctx.barrier()  # every rank has checked the run folder before rank 0 writes into it
    if ctx.is_main:
        if overwrite:
            clear_run_folder(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out_dir / "config.json")
        _truncate_log(out_dir / "log.csv", first - 1)
        _truncate_log(out_dir / "eval.csv", first - 1)
        log_columns = _columns_of(out_dir / "log.csv", LOG_COLUMNS)  # once: a run's header does not change
    net = model
    if ctx.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)
    last = cfg.steps if until is None else min(until, cfg.steps)
    bar = ProgressBar(cfg.steps, cfg.log_every, start=first - 1) if progress and ctx.is_main else None
    started = time.perf_counter() - elapsed_before
    last_checkpoint = time.perf_counter()
    for step in range(first, last + 1):
        lr = learning_rate(cfg, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        model.train()
        batch = draw_batch(windows, cfg, generator, n_rotations)
        W, mask = batch["W"][local].to(device), batch["mask"][local].to(device)
        rotations = None if batch["rotations"] is None else batch["rotations"][local].to(device)
        terms = optimisation_step(net, optimizer, cfg, W, mask, rotations, step)
        logged = {k: ctx.mean(v).item() for k, v in terms.items()}
        if not math.isfinite(logged["loss"]):
            raise FloatingPointError(f"training diverged: the loss is {logged['loss']} at step {step}")
        if ctx.is_main:
            _append_row(out_dir / "log.csv", log_columns,
                        {**logged, "step": step, "lr": lr, "seconds": time.perf_counter() - started})
            shown = {"loss": logged["loss"], "reproj": logged["reprojection"]}
            if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
                summary = _summary(evaluate(model, sequences, cfg.window, device, dilation=cfg.dilation))
                _append_row(out_dir / "eval.csv", _columns_of(out_dir / "eval.csv", ("step", *summary)),
                            {"step": step, **summary})
                shown["mpjpe"] = summary["mpjpe_best_flip"]
            if bar is not None:
                bar.update(step, **shown)
        now = time.perf_counter()
        # every rank must agree on checkpointing and stopping (a barrier follows): any rank's
        # signal or clock decides for all
        flags = torch.tensor([float(stop.received is not None),
                              float(bool(cfg.checkpoint_seconds) and now - last_checkpoint >= cfg.checkpoint_seconds),
                              float(max_seconds is not None and now - started >= max_seconds)], dtype=torch.float64)
        interrupted, timed, out_of_time = (ctx.mean(flags) > 0).tolist()
        if (cfg.checkpoint_every and step % cfg.checkpoint_every == 0) or step == last or timed or interrupted \
                or out_of_time:
            if ctx.is_main:
                save_checkpoint(out_dir / "checkpoint.pt", step=step, model=model, optimizer=optimizer,
                                generator=generator, elapsed=time.perf_counter() - started, config=asdict(cfg))
            ctx.barrier()
            last_checkpoint = time.perf_counter()
        if interrupted:
            if bar is not None:
                bar.stream.write("\n")
            raise Interrupted(f"{stop.received or 'a signal'} at step {step}: checkpoint written to "
                              f"{out_dir / 'checkpoint.pt'}; continue with --resume")
        if out_of_time and step < last:
            last = step
            break
    if last < cfg.steps:
        return {"stopped_at": last} if ctx.is_main else {}
    result = _finish(cfg, model, sequences, device, out_dir, time.perf_counter() - started) if ctx.is_main else {}
    ctx.barrier()
    return result


def _finish(cfg, model, sequences, device, out_dir: Path, seconds: float) -> dict:
    atomic.save_torch(out_dir / "model.pt", model.state_dict())
    scores = report(model, sequences, cfg.window, device, dilation=cfg.dilation)
    summary = _summary(scores["per_sequence"])
    result = {**summary, "train_seconds": seconds, "steps": cfg.steps,
              "tracks_fingerprints": [s.tracks_fingerprint() for s in sequences], **scores}
    if summary:
        _append_row(out_dir / "eval.csv", _columns_of(out_dir / "eval.csv", ("step", *summary)),
                    {"step": cfg.steps, **summary})
    atomic.write_json(out_dir / "metrics.json", result)  # before the plots: a plotting failure never loses it
    if cfg.plots:
        write_plots(model, sequences[0], cfg.window, out_dir, device, dilation=cfg.dilation)
    return result


def write_plots(model, sequence, window: int, out_dir: Path, device="cpu", dilation: int = 1) -> bool:
    """loss.png and (with ground truth) reconstruction.png; without matplotlib a one-line note
    and False: plots are optional, the metrics are written before them."""
    from .plots import have_matplotlib, plot_losses, plot_reconstructions, sequence_edges

    if not have_matplotlib():
        print("note: matplotlib is not installed; no plots written (pip install matplotlib)", file=sys.stderr)
        return False
    if (out_dir / "log.csv").is_file():
        plot_losses(out_dir / "log.csv", out_dir / "loss.png")
    if sequence.S is not None:
        recon = reconstruct_sequence(model, sequence, window, device, dilation=dilation)
        plot_reconstructions(recon["gt"].numpy(), recon["pred"].numpy(), out_dir / "reconstruction.png",
                             edges=sequence_edges(sequence))
    return True


def _summary(per_sequence: dict) -> dict:
    """One flat row of metrics: the single sequence's, or the mean over several."""
    if not per_sequence:
        return {}
    return per_sequence.get("mean", next(iter(per_sequence.values())))


def _columns_of(path: Path, default) -> tuple:
    """The header of the CSV file at ``path``, or ``default`` where it has none: a run resumed
    from a log written before a column was added keeps that log's columns instead of
    misaligning its rows."""
    if path.is_file() and path.stat().st_size:
        with path.open(newline="") as f:
            header = next(csv.reader(f), None)
        if header:
            return tuple(header)
    return tuple(default)


def _append_row(path: Path, columns, row: dict) -> None:
    new = not path.is_file() or path.stat().st_size == 0
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns), restval="nan", extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow(row)


def _truncate_log(path: Path, keep_through: int) -> None:
    """Drops rows after step ``keep_through`` (0: all of them): a resumed run rewrites them."""
    if not path.is_file():
        return
    if keep_through == 0:
        path.unlink()
        return
    kept, previous = [], 0
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        for r in reader:  # a kill -9 mid-write can leave a cut last row: stop at the first bad one
            step = r.get("step") or ""
            if None in r.values() or None in r or not step.isdigit() or not previous < int(step) <= keep_through:
                break
            kept.append(r)
            previous = int(step)
    text = io.StringIO()
    if reader.fieldnames:
        writer = csv.DictWriter(text, fieldnames=reader.fieldnames)
        writer.writeheader()
        writer.writerows(kept)
    atomic.write_text(path, text.getvalue())
