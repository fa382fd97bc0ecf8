"""The registry of :func:`procrustes.gpa`'s backward modes.

One place names each mode, says what it supports and points to the function that implements
it; ``gpa()`` validates and dispatches from here, and the configuration, benchmarks, tests and
docs read it. Every capability below is a measured fact: tests/test_gpa_modes.py takes its rows
from :data:`MODES`, checks each capability declared True (gradcheck, gradgradcheck, ...) and
checks that asking for one declared False raises a clear error (never a silent zero or wrong
derivative). docs/gpa.md's capability table is :func:`capability_table`, checked by a test.

A mode's ``backward`` takes the flattened inputs ``S`` (B, F, P, 3) and ``w`` (B, F, P) or
None, the fused no-grad forward's 7 outputs ``fixed_point`` (aligned, rotations, translations,
scales, mean, n_iter, converged) and the :class:`GPAOptions`, and returns the 7 outputs with
its gradient attached (same forward values).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

from . import gpa_implicit, gpa_one_step, gpa_unroll, prn


class GPAOptions(NamedTuple):
    """The ``gpa`` op's scalar arguments, in its order."""

    tol: float
    max_iter: int
    scale: bool
    center: bool
    init_mean: bool


# What a mode's gradient is the exact derivative of.
STEP = "step"  # one Procrustes step against the detached converged mean (the mean held fixed)
ITERATIONS = "iterations"  # the iterations as executed (the forward's n_iter held fixed)
FIXED_POINT = "fixed_point"  # the converged fixed point (a tight tol makes it exact), any loss
# The converged fixed point in another gauge (PRN's sum_i omega_i = 0, not the output's R_1 = I):
# exact only for losses invariant to a global rotation of the aligned sequence (docs/prn.md).
FIXED_POINT_INVARIANT = "fixed_point_invariant"
DERIVATIVES = {
    STEP: "one step against the detached mean",
    ITERATIONS: "the iterations as executed",
    FIXED_POINT: "the converged fixed point",
    FIXED_POINT_INVARIANT: "the converged fixed point, for rotation-invariant losses only",
}

# GPAResult fields that can carry a gradient ("scales" only with scale=True: ones otherwise).
DIFFERENTIABLE_OUTPUTS = ("aligned", "rotations", "translations", "scales", "mean")

# The options a mode may lack: capability field -> (what asking for it looks like, the value it then needs).
_OPTIONS = {"weights": ("weights", "weights=None"), "scale": ("scale=True", "scale=False"),
            "uncentered": ("center=False", "center=True")}


@dataclass(frozen=True)
class BackwardMode:
    """One backward mode of :func:`procrustes.gpa` and what it supports."""

    name: str
    summary: str  # one line, no parentheses (it is quoted in error messages)
    backward: Callable  # (S, w, fixed_point, options) -> the 7 outputs, gradient attached
    derivative: str  # a DERIVATIVES key: what the gradient is the exact derivative of
    outputs: tuple  # the GPAResult fields that receive a gradient
    weights: bool  # accepts weights
    scale: bool  # supports scale=True
    uncentered: bool  # supports center=False
    weight_grad: bool  # weights that require grad receive their gradient (False: gpa() refuses them)
    double_backward: bool  # its gradient is itself differentiable (False: differentiating it raises)
    forward_ad: bool  # forward-mode AD, torch.func.jvp / dual tensors (False: gpa() refuses dual inputs)
    torch_func: bool  # reverse mode under torch.func: grad, vjp, jacrev (False: gpa() refuses them)
    vmap: bool  # runs under torch.func.vmap (False: gpa() refuses it; gpa is batched already)
    baseline: bool = False  # a published gradient reimplemented for comparison (PRN), not a layer mode

    def __post_init__(self):
        if self.derivative not in DERIVATIVES:
            raise ValueError(f"BackwardMode {self.name!r}: derivative must be one of {tuple(DERIVATIVES)}")
        if not set(self.outputs) <= set(DIFFERENTIABLE_OUTPUTS) or "aligned" not in self.outputs:
            raise ValueError(f"BackwardMode {self.name!r}: outputs must include 'aligned' and be among "
                             f"{DIFFERENTIABLE_OUTPUTS}")
        if self.weight_grad and not self.weights:
            raise ValueError(f"BackwardMode {self.name!r}: weight_grad needs weights")
        if "\n" in self.summary or "(" in self.summary:
            raise ValueError(f"BackwardMode {self.name!r}: summary must be one line without parentheses")

    def differentiated_outputs(self, scale: bool) -> tuple:
        """The GPAResult fields that carry a gradient under these options."""
        return tuple(o for o in self.outputs if o != "scales" or scale)

    def check_options(self, *, weights: bool, scale: bool, center: bool) -> None:
        """ValueError naming the options this mode lacks, if any was asked for."""
        asked = {"weights": weights, "scale": scale, "uncentered": not center}
        refused = [cap for cap, wanted in asked.items() if wanted and not getattr(self, cap)]
        if not refused:
            return
        missing = [cap for cap in _OPTIONS if not getattr(self, cap)]
        if len(missing) == 1:
            what = f"supports {_OPTIONS[missing[0]][1]} only"
        else:
            what = "supports neither " + " nor ".join(_OPTIONS[cap][0] for cap in missing)
        got = ", ".join(_OPTIONS[cap][0] for cap in refused)
        others = "; ".join(f"modes with {_OPTIONS[cap][0]}: {', '.join(names_with(cap)) or 'none'}" for cap in refused)
        raise ValueError(f"gpa: backward={self.name!r} ({self.summary}) {what}; got {got} ({others})")


MODES: dict[str, BackwardMode] = {
    mode.name: mode
    for mode in (
        BackwardMode(
            name="one_step",
            summary="one differentiable Procrustes step against the detached converged mean; cheap, the paper's choice",
            backward=gpa_one_step.one_step, derivative=STEP,
            outputs=("aligned", "rotations", "translations", "scales"),
            weights=True, scale=True, uncentered=True, weight_grad=True, double_backward=True, forward_ad=True,
            torch_func=True, vmap=True,
        ),
        BackwardMode(
            name="unroll",
            summary="autograd through the iterations as executed; memory grows with n_iter",
            backward=gpa_unroll.unroll, derivative=ITERATIONS,
            outputs=("aligned", "rotations", "translations", "scales", "mean"),
            weights=True, scale=True, uncentered=True, weight_grad=True, double_backward=True, forward_ad=True,
            torch_func=True, vmap=False,  # each sequence runs its own iteration count: data-dependent
        ),
        BackwardMode(
            name="implicit",
            summary="exact derivative of the converged fixed point by the implicit function theorem",
            backward=gpa_implicit.implicit, derivative=FIXED_POINT,
            outputs=("aligned", "rotations", "translations", "mean"),
            weights=True, scale=False, uncentered=True, weight_grad=False, double_backward=False, forward_ad=False,
            torch_func=False, vmap=False,
        ),
        BackwardMode(
            name="prn",
            summary="PRN's published dense-Jacobian gradient of aligned, Park et al. ECCV 2020",
            backward=prn.backward_prn, derivative=FIXED_POINT_INVARIANT, outputs=("aligned",),
            weights=False, scale=False, uncentered=False, weight_grad=False, double_backward=False,
            forward_ad=False, torch_func=False, vmap=False, baseline=True,
        ),
        BackwardMode(
            name="prn_vjp",
            summary="PRN's gradient of aligned as a vector-Jacobian product, without the dense Jacobian",
            backward=prn.backward_prn_vjp, derivative=FIXED_POINT_INVARIANT, outputs=("aligned",),
            weights=False, scale=False, uncentered=False, weight_grad=False, double_backward=False,
            forward_ad=False, torch_func=False, vmap=False, baseline=True,
        ),
    )
}

DEFAULT = "one_step"

CAPABILITIES = ("weights", "scale", "uncentered", "weight_grad", "double_backward", "forward_ad", "torch_func",
                "vmap")


def names() -> tuple:
    """The mode names, in the registry's order."""
    return tuple(MODES)


def names_with(capability: str, value: bool = True) -> tuple:
    """The names of the modes whose ``capability`` field equals ``value``."""
    return tuple(name for name, mode in MODES.items() if getattr(mode, capability) == value)


def get_mode(name) -> BackwardMode:
    """The mode called ``name``; ValueError listing the valid names otherwise."""
    mode: Optional[BackwardMode] = MODES.get(name) if isinstance(name, str) else None
    if mode is None:
        raise ValueError(f"gpa: backward must be one of {names()}; got {name!r}")
    return mode


def describe(indent: str = "") -> str:
    """One line per mode, ``name``: summary (for docstrings and help texts)."""
    return "\n".join(f"{indent}- ``{name}``: {mode.summary}" for name, mode in MODES.items())


def capability_table() -> str:
    """The modes' capabilities as a markdown table (docs/gpa.md holds exactly this)."""
    yes = lambda flag: "yes" if flag else "no"  # noqa: E731
    lines = [
        "| mode | exact derivative of | outputs with a gradient | weights | `scale=True` | `center=False` "
        "| gradient to weights | double backward | forward AD | torch.func grad, vjp, jacrev | vmap |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in MODES.items():
        cells = [f"`{name}`", DERIVATIVES[m.derivative], ", ".join(m.outputs),
                 *(yes(getattr(m, cap)) for cap in CAPABILITIES)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
