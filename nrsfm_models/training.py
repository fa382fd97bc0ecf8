"""Training and evaluation on windows of one or more sequences, seeded and deterministic on CPU."""
from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from . import metrics
from .data import load_akhter_mat, load_npz, make_windows, mocap_sequence
from .data.windows import Windows
from .losses import nrsfm_loss
from .models import NRSfMNet


@dataclass
class TrainConfig:
    sequence: str = "data/npz/akhter_drink.npz"
    window: int = 32
    stride: int = 8
    steps: int = 300
    batch: int = 16
    lr: float = 1e-3
    seed: int = 0
    alpha: float = 9.0
    beta: float = 0.1
    use_gpa: bool = True
    use_context: bool = True
    use_nuclear: bool = True
    all_one_series: bool = False
    gpa_backward: str = "one_step"
    mean_loss_weight: float = 0.0
    use_canonicalization: bool = False
    n_basis: int = 10
    width: int = 256
    out_dir: str = "runs/demo"
    log_every: int = 25
    plots: bool = True
    extras: dict = field(default_factory=dict)


ROOT = Path(__file__).resolve().parents[1]


def load_sequence(path: str):
    """A .mat (Akhter) or .npz sequence; a relative path is looked up from the working
    directory, then from the repository (where the bundled data lives)."""
    p = Path(path)
    if not p.exists() and not p.is_absolute() and (ROOT / p).exists():
        p = ROOT / p
    if p.suffix == ".bvh":
        return mocap_sequence(p, every=4)  # 120 fps -> 30 fps, trajectory cameras (cameras.py)
    return load_akhter_mat(p) if p.suffix == ".mat" else load_npz(p)


def reconstruct(model: NRSfMNet, windows: Windows) -> torch.Tensor:
    """C3DPO protocol: the reconstruction in the camera frame, with the input xy of visible points
    in place of the reprojected ones (normalised units, like the windows)."""
    model.eval()
    with torch.no_grad():
        out = model(windows.W, windows.mask, with_gpa=False)
    recon = out["camera_shape"].clone()
    recon[..., :2] = torch.where(windows.mask[..., None] > 0, windows.W, recon[..., :2])
    return recon


def evaluate(model: NRSfMNet, windows: Windows, sequence_windows: Optional[Windows] = None) -> dict:
    """Per-frame metrics over ``windows`` (normalised units), and the Akhter/Dai metric over the
    whole sequence rebuilt from the non-overlapping ``sequence_windows`` (original units)."""
    pred = reconstruct(model, windows).flatten(0, 1)
    gt, mask = windows.S.flatten(0, 1), windows.mask.flatten(0, 1)
    result = {"mpjpe_best_flip": metrics.mpjpe_best_flip(pred, gt, mask), "stress": metrics.stress(pred, gt, mask),
              "e3d_flip": metrics.e3d(pred, gt, "flip", mask)}
    if sequence_windows is not None:
        scale = sequence_windows.scale[:, None, None, None]
        full_pred = (reconstruct(model, sequence_windows) * scale).flatten(0, 1)
        full_gt = (sequence_windows.S * scale).flatten(0, 1)
        result["akhter_error"] = metrics.akhter_error(full_pred, full_gt)
    return result


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        return _train(cfg, progress)
    finally:
        torch.use_deterministic_algorithms(deterministic)


def _train(cfg: TrainConfig, progress: bool) -> dict:
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    sequence = load_sequence(cfg.sequence)
    windows = make_windows(sequence, cfg.window, cfg.stride)
    model = build_model(cfg, windows.W.shape[2])
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    log_path = out_dir / "log.csv"
    started = time.perf_counter()
    with log_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "loss", "reprojection", "nuclear", "seconds"])
        for step in range(1, cfg.steps + 1):
            model.train()
            idx = torch.randint(len(windows), (cfg.batch,), generator=generator)
            terms = nrsfm_loss(model(windows.W[idx], windows.mask[idx]), windows.W[idx], windows.mask[idx],
                               cfg.alpha, cfg.beta, cfg.use_nuclear, cfg.mean_loss_weight)
            optimizer.zero_grad()
            terms["loss"].backward()
            optimizer.step()
            writer.writerow([step, terms["loss"].item(), terms["reprojection"].item(),
                             terms.get("nuclear", torch.tensor(float("nan"))).item(), time.perf_counter() - started])
            if progress and (step % cfg.log_every == 0 or step == cfg.steps):
                print(f"  step {step:4d}/{cfg.steps}  loss {terms['loss'].item():.4f}  "
                      f"reproj {terms['reprojection'].item():.4f}", flush=True)
    torch.save(model.state_dict(), out_dir / "model.pt")
    sequence_windows = make_windows(sequence, cfg.window, cfg.window)
    result = evaluate(model, windows, sequence_windows)
    result["train_seconds"] = time.perf_counter() - started
    if cfg.plots:
        from .plots import plot_losses, plot_reconstructions

        plot_losses(log_path, out_dir / "loss.png")
        plot_reconstructions(sequence_windows.S[0].numpy(), reconstruct(model, sequence_windows)[0].numpy(),
                             out_dir / "reconstruction.png")
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    return result


def build_model(cfg: TrainConfig, n_points: int) -> NRSfMNet:
    return NRSfMNet(n_points, n_basis=cfg.n_basis, use_context=cfg.use_context, use_gpa=cfg.use_gpa,
                    all_one_series=cfg.all_one_series, gpa_backward=cfg.gpa_backward, width=cfg.width,
                    use_canonicalization=cfg.use_canonicalization)


def load_model(cfg: TrainConfig, path, n_points: int) -> NRSfMNet:
    model = build_model(cfg, n_points)
    model.load_state_dict(torch.load(path, weights_only=True))
    return model
