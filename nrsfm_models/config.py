"""Training configurations: one dataclass, read from and written to JSON files.

Every run writes its full configuration to ``config.json`` beside its outputs, so that a run can
be evaluated, resumed or repeated from its folder alone.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Union

from procrustes import gpa_modes

from . import atomic

from .errors import ConfigError
from .models.basis_init import BASIS_INITS
from .models.onednn_linear import LINEAR_BACKENDS
from .models.pipeline import GPA_GROUPINGS
from .resources import config_path

GPA_BACKWARDS = gpa_modes.names()  # the registered GPA backward modes


@dataclass
class TrainConfig:
    # Defaults: the configuration the accuracy protocol chose on development data only
    # (protocol.py, protocol.CHOSEN; docs/results.md reports it on the Akhter sequences with
    # three seeds): 3000 steps of 16 windows of 32 frames, K = 5, the scale-free nuclear term
    # with beta = 0.1 (session 18, over three seeds with onednn; 0.3 from session 12, 1 before)
    # and a x0.1 lr step at 80 %. The paper's printed loss (not scale-free: |S^|_* / F, also with
    # beta = 0.1) flattens depth; it stays available as configs/paper.json.
    # data: one sequence or a list with the same number of points; each a file (.mat, .npz, .bvh)
    # or a bundled name (resources.py: "akhter_drink", "cmu_mocap_bvh/scaled_131_01.bvh")
    sequence: Union[str, list] = "akhter_drink"
    window: int = 32
    stride: int = 8
    dilation: int = 1  # frames of a window this many apart (data/windows.py)
    augment_inplane: float = 0.0  # C3DPO's in-plane rotation augmentation: max angle, radians
    # each visible point of each training window hidden with this probability (0: off), for a
    # model that will meet tracks with gaps it was not trained on (docs/results.md)
    hide_points: float = 0.0
    # optimisation
    steps: int = 3000
    batch: int = 16  # windows per step, over all processes together
    lr: float = 1e-3
    lr_milestones: list = field(default_factory=lambda: [0.8])  # fractions of `steps` where lr *= lr_gamma
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    seed: int = 0
    device: str = "cpu"  # "cpu", "cuda" or "auto"; under torchrun each rank takes its own GPU
    # loss
    alpha: float = 9.0
    beta: float = 0.1
    use_nuclear: bool = True
    nuclear_scale_free: bool = True  # |S^|_* / |S^|_F instead of |S^|_* / F (losses.py)
    # the frames one nuclear norm stacks: each window's, aligned by its own GPA (the paper), or
    # the whole batch's, aligned together by one GPA (models/pipeline.py)
    nuclear_over: str = "window"
    mean_loss_weight: float = 0.0
    temporal_weight: float = 0.0  # weight of the depth's roughness over a window's frames (losses.py)
    use_canonicalization: bool = False
    # model
    use_gpa: bool = True
    use_context: bool = True
    all_one_series: bool = False
    gpa_backward: str = "one_step"
    n_basis: int = 5
    # the shape basis's start: near zero ("random", the paper's) or BMM's mean shape and principal
    # deformations on the training tracks ("bmm", models/basis_init.py)
    basis_init: str = "random"
    width: int = 256
    linear_backend: str = "onednn"  # 0.68-0.89 of aten's step time here; the two round differently (docs/nrsfm.md)
    # outputs
    out_dir: str = "runs/demo"
    log_every: int = 25
    eval_every: int = 0  # 0: evaluate once, at the end
    # a checkpoint every this many steps and at least every checkpoint_seconds (0: off), and
    # always at the end and on SIGINT/SIGTERM: an interruption loses at most a minute of work
    checkpoint_every: int = 500
    checkpoint_seconds: float = 60.0
    plots: bool = True
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        problems = [p for p in (_check(self, f.name) for f in fields(self)) if p]
        if problems:
            raise ConfigError("config: " + "; ".join(problems))

    def sequence_paths(self) -> list:
        return [self.sequence] if isinstance(self.sequence, str) else list(self.sequence)


# What each field means, for ``nrsfm train --help`` (help_text) and docs/nrsfm.md.
FIELD_HELP = {
    "sequence": "a sequence file (.npz, .csv, .json, .mat, .bvh) or bundled name, or a list of them",
    "window": "frames per training window", "stride": "frames between window starts",
    "dilation": "frames of a window this many apart (1: consecutive; lowered for short sequences)",
    "augment_inplane": "max in-plane rotation augmentation, radians (C3DPO)",
    "hide_points": "probability of hiding each visible point of a training window (0: off)",
    "steps": "training steps", "batch": "windows per step (over all processes)", "lr": "Adam learning rate",
    "lr_milestones": "fractions of the run where lr *= lr_gamma", "lr_gamma": "lr decay factor",
    "weight_decay": "Adam weight decay", "seed": "random seed (same seed, same run on the same CPU)",
    "device": "cpu, cuda or auto", "alpha": "weight of the reprojection term", "beta": "weight of the nuclear term",
    "use_nuclear": "use the nuclear-norm term", "nuclear_scale_free": "nuclear norm / Frobenius norm (else / F)",
    "nuclear_over": "window (each window's frames, GPA per window) or batch (all the batch's frames, one GPA)",
    "mean_loss_weight": "weight of the paper's mean-shape loss (0: off)",
    "temporal_weight": "weight of the depth's frame-to-frame roughness in each window (0: off)",
    "use_canonicalization": "C3DPO's canonicalisation loss", "use_gpa": "the GPA layer in training",
    "use_context": "the context (sequence) layer", "all_one_series": "context layer with an all-one series vector",
    "gpa_backward": f"GPA backward mode: {', '.join(GPA_BACKWARDS)}", "n_basis": "shape basis size K",
    "basis_init": "random (near zero) or bmm (the shape basis starts from BMM's shapes of the training tracks)",
    "width": "hidden width of the networks",
    "linear_backend": "aten (torch's BLAS) or onednn: the library of the linear layers' float32 CPU products "
                      "(on a GPU both run torch's own kernels; where torch lacks oneDNN, onednn trains as aten)",
    "out_dir": "the run folder", "log_every": "progress line every N steps",
    "eval_every": "evaluate every N steps (0: at the end only)", "checkpoint_every": "checkpoint every N steps (0: off)",
    "checkpoint_seconds": "checkpoint at least every T seconds (0: off)", "plots": "write PNG plots",
    "extras": "free-form notes kept in config.json",
}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check(cfg, name: str):
    """None, or what is wrong with the field ``name`` (the message names it)."""
    v = getattr(cfg, name)
    positive_ints = ("window", "stride", "dilation", "steps", "batch", "n_basis", "width", "log_every")
    if name in positive_ints:
        return None if _is_int(v) and v >= 1 else f"{name} must be a positive integer (got {v!r})"
    if name in ("seed", "eval_every", "checkpoint_every"):
        return None if _is_int(v) and v >= 0 else f"{name} must be an integer >= 0 (got {v!r})"
    if name == "hide_points":
        return None if _is_number(v) and 0 <= v < 1 else f"hide_points must be a probability in [0, 1) (got {v!r})"
    if name in ("lr", "lr_gamma"):
        return None if _is_number(v) and v > 0 else f"{name} must be a number > 0 (got {v!r})"
    if name in ("augment_inplane", "weight_decay", "alpha", "beta", "mean_loss_weight", "temporal_weight",
                "checkpoint_seconds"):
        return None if _is_number(v) and v >= 0 else f"{name} must be a number >= 0 (got {v!r})"
    if name in ("use_nuclear", "nuclear_scale_free", "use_canonicalization", "use_gpa", "use_context",
                "all_one_series", "plots"):
        return None if isinstance(v, bool) else f"{name} must be true or false (got {v!r})"
    if name == "lr_milestones":
        ok = isinstance(v, list) and all(_is_number(m) and 0 < m < 1 for m in v)
        return None if ok else f"lr_milestones must be a list of fractions of the run in (0, 1) (got {v!r})"
    if name == "nuclear_over":
        if v not in GPA_GROUPINGS:
            return f"nuclear_over must be one of {GPA_GROUPINGS} (got {v!r})"
        if v == "batch" and not cfg.use_gpa:
            return "nuclear_over='batch' needs use_gpa=true: it is the GPA layer that aligns the batch's frames together"
        # two (3 P B F)^2 matrices: ~32 GB in float32 at 16 x 32 frames of 41 points
        if v == "batch" and cfg.gpa_backward == "prn":
            return ("nuclear_over='batch' with gpa_backward='prn' would build the dense PRN Jacobian over every frame "
                    "of the batch; use gpa_backward='prn_vjp' (the same derivative) or nuclear_over='window'")
        return None
    if name == "basis_init":
        return None if v in BASIS_INITS else f"basis_init must be one of {BASIS_INITS} (got {v!r})"
    if name == "gpa_backward":
        return None if v in GPA_BACKWARDS else f"gpa_backward must be one of {GPA_BACKWARDS} (got {v!r})"
    if name == "linear_backend":
        return None if v in LINEAR_BACKENDS else f"linear_backend must be one of {LINEAR_BACKENDS} (got {v!r})"
    if name == "device":
        return None if v in ("cpu", "cuda", "auto") else f"device must be 'cpu', 'cuda' or 'auto' (got {v!r})"
    if name == "sequence":
        ok = (isinstance(v, str) and v) or (isinstance(v, list) and v and all(isinstance(s, str) and s for s in v))
        return None if ok else f"sequence must be a file or bundled name, or a non-empty list of them (got {v!r})"
    if name == "out_dir":
        return None if isinstance(v, str) and v else f"out_dir must be a folder name (got {v!r})"
    if name == "extras":
        return None if isinstance(v, dict) else f"extras must be a JSON object (got {v!r})"
    return None


def help_text() -> str:
    """Every config key with its default and meaning (``nrsfm train --help``)."""
    defaults = TrainConfig()
    return "\n".join(f"  {f.name:<22} {json.dumps(getattr(defaults, f.name)):<16} {FIELD_HELP.get(f.name, '')}"
                     for f in fields(TrainConfig))


FIELD_NAMES = frozenset(f.name for f in fields(TrainConfig))
# Keys added after run folders had been saved, with the value every run saved before them used.
# A saved run's config.json lacks them, and must not pick up today's default instead.
ADDED_LATER = {"dilation": 1, "hide_points": 0.0, "linear_backend": "aten", "temporal_weight": 0.0,
               "nuclear_over": "window", "basis_init": "random"}


def saved_run_values(values: dict) -> dict:
    """A saved run's config.json values, with the keys it predates at the value it ran with."""
    return {**ADDED_LATER, **values}


def config_from_dict(values: dict, base: TrainConfig = None) -> TrainConfig:
    unknown = sorted(set(values) - FIELD_NAMES)
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown}; known: {sorted(FIELD_NAMES)}")
    return replace(base or TrainConfig(), **values)


def load_config(reference, saved_run: bool = False) -> TrainConfig:
    """A JSON file of TrainConfig fields, or a bundled config's name (resources.config_path).
    A bundled or hand-written config takes today's defaults for the keys it leaves out; a run's
    own config.json (``saved_run``) takes, for keys newer than it, the value it ran with."""
    path = config_path(reference)
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a JSON object of TrainConfig fields")
    return config_from_dict(saved_run_values(values) if saved_run else values)


def save_config(cfg: TrainConfig, path) -> None:
    atomic.write_json(path, asdict(cfg))


def parse_overrides(items) -> dict:
    """["steps=500", "use_gpa=false", "sequence=a.npz"] -> {"steps": 500, ...}: values are read
    as JSON where they parse, else kept as strings."""
    values = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like key=value")
        try:
            values[key] = json.loads(text)
        except json.JSONDecodeError:
            values[key] = text
    return values
