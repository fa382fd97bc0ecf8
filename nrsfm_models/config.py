"""Training configurations: one dataclass, read from and written to JSON files.

Every run writes its full configuration to ``config.json`` beside its outputs, so that a run can
be evaluated, resumed or repeated from its folder alone.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Union

from procrustes import gpa_modes

from .resources import config_path

GPA_BACKWARDS = gpa_modes.names()  # the registered GPA backward modes


@dataclass
class TrainConfig:
    # data: one sequence or a list with the same number of points; each a file (.mat, .npz, .bvh)
    # or a bundled name (resources.py: "akhter_drink", "cmu_mocap_bvh/scaled_131_01.bvh")
    sequence: Union[str, list] = "akhter_drink"
    window: int = 32
    stride: int = 8
    augment_inplane: float = 0.0  # C3DPO's in-plane rotation augmentation: max angle, radians
    # optimisation
    steps: int = 300
    batch: int = 16  # windows per step, over all processes together
    lr: float = 1e-3
    lr_milestones: list = field(default_factory=list)  # fractions of `steps` where lr *= lr_gamma
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    seed: int = 0
    device: str = "cpu"  # "cpu", "cuda" or "auto"; under torchrun each rank takes its own GPU
    # loss (the paper's alpha = 9, beta = 0.1)
    alpha: float = 9.0
    beta: float = 0.1
    use_nuclear: bool = True
    nuclear_scale_free: bool = False  # |S^|_* / |S^|_F instead of |S^|_* / F (losses.py)
    mean_loss_weight: float = 0.0
    use_canonicalization: bool = False
    # model
    use_gpa: bool = True
    use_context: bool = True
    all_one_series: bool = False
    gpa_backward: str = "one_step"
    n_basis: int = 10
    width: int = 256
    # outputs
    out_dir: str = "runs/demo"
    log_every: int = 25
    eval_every: int = 0  # 0: evaluate once, at the end
    checkpoint_every: int = 0  # 0: one checkpoint, at the end
    plots: bool = True
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        problems = []
        for name in ("window", "stride", "steps", "batch", "n_basis", "width", "log_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                problems.append(f"{name} must be a positive integer (got {getattr(self, name)!r})")
        if self.gpa_backward not in GPA_BACKWARDS:
            problems.append(f"gpa_backward must be one of {GPA_BACKWARDS} (got {self.gpa_backward!r})")
        if not all(isinstance(m, (int, float)) and 0 < m < 1 for m in self.lr_milestones):
            problems.append(f"lr_milestones must be fractions of the run in (0, 1) (got {self.lr_milestones!r})")
        if self.device not in ("cpu", "cuda", "auto"):
            problems.append(f"device must be 'cpu', 'cuda' or 'auto' (got {self.device!r})")
        if not self.sequence_paths():
            problems.append("sequence must name at least one file")
        if problems:
            raise ValueError("TrainConfig: " + "; ".join(problems))

    def sequence_paths(self) -> list:
        return [self.sequence] if isinstance(self.sequence, str) else list(self.sequence)


FIELD_NAMES = frozenset(f.name for f in fields(TrainConfig))


def config_from_dict(values: dict, base: TrainConfig = None) -> TrainConfig:
    unknown = sorted(set(values) - FIELD_NAMES)
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown}; known: {sorted(FIELD_NAMES)}")
    return replace(base or TrainConfig(), **values)


def load_config(reference) -> TrainConfig:
    """A JSON file of TrainConfig fields, or a bundled config's name (resources.config_path)."""
    path = config_path(reference)
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"config file {path} is not valid JSON: {exc}") from None
    if not isinstance(values, dict):
        raise ValueError(f"config file {path} must hold a JSON object of TrainConfig fields")
    return config_from_dict(values)


def save_config(cfg: TrainConfig, path) -> None:
    Path(path).write_text(json.dumps(asdict(cfg), indent=2) + "\n")


def parse_overrides(items) -> dict:
    """["steps=500", "use_gpa=false", "sequence=a.npz"] -> {"steps": 500, ...}: values are read
    as JSON where they parse, else kept as strings."""
    values = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} must look like key=value")
        try:
            values[key] = json.loads(text)
        except json.JSONDecodeError:
            values[key] = text
    return values
