"""The training loop: seeded and deterministic on CPU, resumable, and the same in one process and
under ``torchrun`` (distributed.py).

A run folder holds ``config.json`` (the full configuration), ``log.csv`` (one row per step),
``eval.csv`` (metrics every ``eval_every`` steps), ``checkpoint.pt`` (to resume), ``model.pt``
(the final weights), ``metrics.json`` and the PNG plots.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from . import distributed
from .checkpoint import load_checkpoint, load_weights, restore, save_checkpoint
from .config import TrainConfig, config_from_dict, save_config
from .data import concat_windows, load_akhter_mat, load_npz, make_windows, mocap_sequence
from .data.sequence import DataError
from .evaluation import evaluate, reconstruct_sequence, report
from .losses import nrsfm_loss
from .models import NRSfMNet
from .models.canonical import random_rotations
from .progress import ProgressBar
from .resources import sequence_path

LOG_COLUMNS = ("step", "loss", "reprojection", "nuclear", "canonicalization", "mean_shape", "lr", "seconds")


def load_sequence(reference):
    """A .mat (Akhter), .npz or .bvh (CMU mocap, 120 fps taken every 4th frame, with the seeded
    trajectory cameras of data/cameras.py) sequence: a file or a bundled name (resources.py)."""
    p = sequence_path(reference)
    if p.suffix == ".bvh":
        return mocap_sequence(p, every=4)
    if p.suffix == ".mat":
        return load_akhter_mat(p)
    if p.suffix == ".npz":
        return load_npz(p)
    raise DataError(f"{reference}: unknown sequence format (expected .mat, .npz or .bvh)")


def build_model(cfg: TrainConfig, n_points: int) -> NRSfMNet:
    return NRSfMNet(n_points, n_basis=cfg.n_basis, use_context=cfg.use_context, use_gpa=cfg.use_gpa,
                    all_one_series=cfg.all_one_series, gpa_backward=cfg.gpa_backward, width=cfg.width,
                    use_canonicalization=cfg.use_canonicalization)


def load_model(cfg: TrainConfig, path, n_points: int) -> NRSfMNet:
    model = build_model(cfg, n_points)
    model.load_state_dict(load_weights(path))
    return model


def load_run(run_dir) -> tuple:
    """(config, model) of a finished or checkpointed run folder."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder: no config.json")
    cfg = config_from_dict(json.loads(config_path.read_text()))
    weights = run_dir / "model.pt" if (run_dir / "model.pt").is_file() else run_dir / "checkpoint.pt"
    state = load_weights(weights)
    n_points = state["predictor.shape_basis.bias"].numel() // 3
    model = build_model(cfg, n_points)
    model.load_state_dict(state)
    return cfg, model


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


def draw_batch(windows, cfg: TrainConfig, generator: torch.Generator, n_rotations: int) -> dict:
    """Every random number of one step, for the whole global batch, from one generator: the
    window indices, the augmentation angles and the canonicalisation rotations. Every rank draws
    the same and keeps its own slice."""
    idx = torch.randint(len(windows), (cfg.batch,), generator=generator)
    W, mask = windows.W[idx], windows.mask[idx]
    if cfg.augment_inplane > 0:
        angles = (torch.rand(W.shape[:2], generator=generator, dtype=W.dtype) * 2 - 1) * cfg.augment_inplane
        W = rotate_inplane(W, angles)
    rotations = None
    if cfg.use_canonicalization:
        rotations = random_rotations(cfg.batch * cfg.window, n_rotations, generator)
        rotations = rotations.view(cfg.batch, cfg.window, n_rotations, 3, 3)
    return {"W": W, "mask": mask, "rotations": rotations}


def _device(cfg: TrainConfig, ctx: distributed.Context) -> torch.device:
    if ctx.world > 1:
        return ctx.device
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def train(cfg: TrainConfig, progress: bool = True, resume: bool = False, until: Optional[int] = None) -> dict:
    """Trains ``cfg``; returns the final metrics (on rank 0; {} on the other ranks).

    ``resume`` continues from ``out_dir/checkpoint.pt``: the continued run reproduces the
    uninterrupted one exactly on CPU. ``until`` stops after that step, as an interruption would
    (with a checkpoint), e.g. to train in chunks under a job-time limit."""
    ctx = distributed.setup()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        return _train(cfg, ctx, progress, resume, until)
    finally:
        torch.use_deterministic_algorithms(deterministic)
        distributed.teardown(ctx)


def _train(cfg: TrainConfig, ctx: distributed.Context, progress: bool, resume: bool, until: Optional[int]) -> dict:
    out_dir = Path(cfg.out_dir)
    device = _device(cfg, ctx)
    local = ctx.shard(cfg.batch)
    sequences = [load_sequence(p) for p in cfg.sequence_paths()]
    windows = concat_windows([make_windows(s, cfg.window, cfg.stride) for s in sequences])
    torch.manual_seed(cfg.seed)
    model = build_model(cfg, windows.W.shape[2]).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    n_rotations = model.canonicalization.n_rotations if model.canonicalization is not None else 0
    first, elapsed_before = 1, 0.0
    if resume:
        state, wanted = load_checkpoint(out_dir / "checkpoint.pt"), asdict(cfg)
        if state["config"] != wanted:
            changed = sorted(k for k in state["config"] if state["config"][k] != wanted.get(k))
            raise ValueError(f"resume: the configuration differs from the checkpoint's in {changed}")
        restore(state, model=model, optimizer=optimizer, generator=generator)
        first, elapsed_before = state["step"] + 1, state["elapsed"]
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out_dir / "config.json")
        _truncate_log(out_dir / "log.csv", first - 1)
        _truncate_log(out_dir / "eval.csv", first - 1)
    net = model
    if ctx.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)
    last = cfg.steps if until is None else min(until, cfg.steps)
    bar = ProgressBar(cfg.steps, cfg.log_every, start=first - 1) if progress and ctx.is_main else None
    started = time.perf_counter() - elapsed_before
    for step in range(first, last + 1):
        lr = learning_rate(cfg, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        model.train()
        batch = draw_batch(windows, cfg, generator, n_rotations)
        W, mask = batch["W"][local].to(device), batch["mask"][local].to(device)
        rotations = None if batch["rotations"] is None else batch["rotations"][local].to(device)
        try:
            terms = nrsfm_loss(net(W, mask, canonical_rotations=rotations), W, mask, cfg.alpha, cfg.beta,
                               cfg.use_nuclear, cfg.mean_loss_weight, cfg.nuclear_scale_free)
        except torch.linalg.LinAlgError as exc:  # the nuclear norm's SVD meets non-finite shapes
            raise FloatingPointError(f"training diverged: non-finite shapes at step {step} ({exc})") from exc
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        optimizer.step()
        logged = {k: ctx.mean(v).item() for k, v in terms.items()}
        if not math.isfinite(logged["loss"]):
            raise FloatingPointError(f"training diverged: the loss is {logged['loss']} at step {step}")
        if ctx.is_main:
            _append_row(out_dir / "log.csv", LOG_COLUMNS,
                        {**logged, "step": step, "lr": lr, "seconds": time.perf_counter() - started})
            shown = {"loss": logged["loss"], "reproj": logged["reprojection"]}
            if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
                summary = _summary(evaluate(model, sequences, cfg.window, device))
                _append_row(out_dir / "eval.csv", ("step", *summary), {"step": step, **summary})
                shown["mpjpe"] = summary["mpjpe_best_flip"]
            if bar is not None:
                bar.update(step, **shown)
        if (cfg.checkpoint_every and step % cfg.checkpoint_every == 0) or step == last:
            if ctx.is_main:
                save_checkpoint(out_dir / "checkpoint.pt", step=step, model=model, optimizer=optimizer,
                                generator=generator, elapsed=time.perf_counter() - started, config=asdict(cfg))
            ctx.barrier()
    if last < cfg.steps:
        return {"stopped_at": last} if ctx.is_main else {}
    result = _finish(cfg, model, sequences, device, out_dir, time.perf_counter() - started) if ctx.is_main else {}
    ctx.barrier()
    return result


def _finish(cfg, model, sequences, device, out_dir: Path, seconds: float) -> dict:
    torch.save(model.state_dict(), out_dir / "model.pt")
    scores = report(model, sequences, cfg.window, device)
    summary = _summary(scores["per_sequence"])
    result = {**summary, "train_seconds": seconds, "steps": cfg.steps, **scores}
    if summary:
        _append_row(out_dir / "eval.csv", ("step", *summary), {"step": cfg.steps, **summary})
    if cfg.plots:
        write_plots(model, sequences[0], cfg.window, out_dir, device)
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def write_plots(model, sequence, window: int, out_dir: Path, device="cpu") -> None:
    from .plots import plot_losses, plot_reconstructions, skeleton_edges

    if (out_dir / "log.csv").is_file():
        plot_losses(out_dir / "log.csv", out_dir / "loss.png")
    if sequence.S is not None:
        recon = reconstruct_sequence(model, sequence, window, device)
        edges = sequence.extras.get("edges")
        if edges is None:  # no skeleton in the file: bones from the body's world-frame median shape
            body = sequence.extras.get("S_world", sequence.S)
            edges = skeleton_edges(np.median(body - body.mean(1, keepdims=True), axis=0))
        plot_reconstructions(recon["gt"].numpy(), recon["pred"].numpy(), out_dir / "reconstruction.png", edges=edges)


def _summary(per_sequence: dict) -> dict:
    """One flat row of metrics: the single sequence's, or the mean over several."""
    if not per_sequence:
        return {}
    return per_sequence.get("mean", next(iter(per_sequence.values())))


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
    with path.open() as f:
        reader = csv.DictReader(f)
        kept = [r for r in reader if int(r["step"]) <= keep_through]
    with path.open("w", newline="") as f:
        if reader.fieldnames:
            writer = csv.DictWriter(f, fieldnames=reader.fieldnames)
            writer.writeheader()
            writer.writerows(kept)
