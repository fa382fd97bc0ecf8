r"""Generalized Procrustes Analysis (GPA) of point-set sequences, as a differentiable layer.

For a sequence of F frames of P corresponding points, GPA finds per-frame rotations (and
optionally scales) that align all frames to their common mean shape; the paper's "GPA layer"
(Deng et al., AAAI 2025). The whole iteration runs in one fused C++ call; gradients come from
one of the backward modes registered in procrustes/gpa_modes.py. Algorithm, gauge, derivations
and the modes' capabilities: docs/gpa.md.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
import torch.autograd.forward_ad as fwAD
from torch import nn

from . import ops  # noqa: F401  (defines the torch.ops.procrustes ops)
from . import gpa_modes
from ._validation import (broadcast_batch_shapes, check_floating_tensor, check_non_negative_weights,
                          check_same_device, check_weights_tensor, compute_dtypes)

REFERENCES = ("first", "mean")
# Backward modes with a derivation for every dimension; the others are derived for D = 3 only.
ANY_DIMENSION_MODES = ("one_step", "unroll", "implicit")


class GPAResult(NamedTuple):
    """Result of :func:`gpa`. ``aligned[..., i, p, :] = scales[..., i] * rotations[..., i] @
    S[..., i, p, :] + translations[..., i]``."""

    aligned: torch.Tensor  # (..., F, P, D)
    rotations: torch.Tensor  # (..., F, D, D); rotations[..., 0, :, :] = I (the gauge)
    translations: torch.Tensor  # (..., F, D)
    scales: torch.Tensor  # (..., F); ones unless scale=True
    mean: torch.Tensor  # (..., P, D), the converged reference shape
    n_iter: torch.Tensor  # (...) int64, iterations run
    converged: torch.Tensor  # (...) bool; False if max_iter was reached or the input is not finite


def _validate(S, weights, tol, max_iter, reference, backward, scale, center=True):
    fn = "gpa"
    check_floating_tensor(S, "S", fn)
    if S.dim() < 3 or S.shape[-1] < 2:
        raise ValueError(f"{fn}: S must have shape (..., F, P, D) with D >= 2 (frames of points as rows); "
                         f"got {tuple(S.shape)}")
    F, P, D = S.shape[-3], S.shape[-2], S.shape[-1]
    if F < 1 or P < D:
        raise ValueError(f"{fn}: S needs F >= 1 frames of P >= D points (D={D}); got F={F}, P={P}")
    shapes = {"S": S.shape[:-3]}
    if weights is not None:
        check_weights_tensor(weights, fn)
        if weights.dim() < 2 or tuple(weights.shape[-2:]) != (F, P):
            raise ValueError(f"{fn}: weights must have shape (..., F, P) = (..., {F}, {P}); got {tuple(weights.shape)}")
        shapes["weights"] = weights.shape[:-2]
        check_same_device(fn, S=S, weights=weights)
    if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
        raise ValueError(f"{fn}: max_iter must be an int >= 1; got {max_iter!r}")
    if not isinstance(tol, (int, float)) or not tol >= 0:
        raise ValueError(f"{fn}: tol must be a non-negative number; got {tol!r}")
    if reference not in REFERENCES:
        raise ValueError(f"{fn}: reference must be one of {REFERENCES}; got {reference!r}")
    mode = gpa_modes.get_mode(backward)
    mode.check_options(weights=weights is not None, scale=bool(scale), center=bool(center))
    if D != 3 and mode.name not in ANY_DIMENSION_MODES:
        raise NotImplementedError(
            f"{fn}: backward={mode.name!r} is derived for 3-D points only; for D={D} use one of "
            f"{', '.join(ANY_DIMENSION_MODES)}")
    return broadcast_batch_shapes(fn, **shapes), mode


def _has_tangent(t: Optional[torch.Tensor]) -> bool:
    """Whether t carries a forward-mode AD tangent (a dual tensor, or inside torch.func.jvp)."""
    return t is not None and fwAD.unpack_dual(t).tangent is not None


def _active_transforms() -> set:
    """The torch.func transforms this call runs under: a subset of {"vmap", "grad", "jvp"}."""
    if torch.compiler.is_compiling():  # Dynamo cannot trace the interpreter stack; it runs no transform
        return set()
    try:
        from torch._C._functorch import TransformType
        from torch._functorch.pyfunctorch import retrieve_all_functorch_interpreters
    except ImportError:  # pragma: no cover - a torch without the private module
        return set()
    names = {TransformType.Vmap: "vmap", TransformType.Grad: "grad", TransformType.Jvp: "jvp"}
    return {names[i.key()] for i in retrieve_all_functorch_interpreters() if i.key() in names}


def _refuse_unsupported_autograd(mode, S, weights):
    """Raise where this call asks for a derivative the mode cannot give (never a silent zero)."""
    if not mode.weight_grad and weights is not None and weights.requires_grad and torch.is_grad_enabled():
        raise ValueError(
            f"gpa: backward={mode.name!r} gives weights no gradient, but the weights require grad; pass "
            f"weights.detach(), or use a mode with weight gradients: {', '.join(gpa_modes.names_with('weight_grad'))}"
        )
    transforms = _active_transforms()
    if "vmap" in transforms and not mode.vmap:
        raise NotImplementedError(
            f"gpa: backward={mode.name!r} does not run under torch.func.vmap; gpa is batched already (any "
            f"leading dims), or use a mode that does: {', '.join(gpa_modes.names_with('vmap')) or 'none'}"
        )
    if "grad" in transforms and not mode.torch_func:
        raise NotImplementedError(
            f"gpa: backward={mode.name!r} does not support the torch.func transforms grad, vjp and jacrev; use "
            f"torch.autograd, or a mode that does: {', '.join(gpa_modes.names_with('torch_func')) or 'none'}"
        )
    if not mode.forward_ad and (_has_tangent(S) or _has_tangent(weights)):
        raise NotImplementedError(
            f"gpa: backward={mode.name!r} does not support forward-mode AD (torch.func.jvp, dual tensors); "
            f"modes that do: {', '.join(gpa_modes.names_with('forward_ad')) or 'none yet'}"
        )


# Dimensions the fused ``gpa`` op serves (csrc/core/gpa.h is a template on D); any other D runs
# the same algorithm as a torch loop.
FUSED_DIMENSIONS = (2, 3)


def _fixed_point(S, w, options):
    """The converged GPA of the flattened (B, F, P, D) inputs: the fused kernel for D = 2 and 3,
    the torch loop (in float64, like the kernel, and returned in S's dtype) for any other D."""
    if S.shape[-1] in FUSED_DIMENSIONS:
        return torch.ops.procrustes.gpa(S, w, *options)
    from . import reference_gpa
    from .polar_nd import solve_dtype

    check_non_negative_weights(w, "gpa")
    wide = solve_dtype(S.device)
    out = reference_gpa.gpa_loop(S.to(wide), None if w is None else w.to(wide), options.tol, options.max_iter,
                                 options.scale, options.center, options.init_mean)
    return (*(x.to(S.dtype) for x in out[:5]), out[5], out[6])


def gpa(
    S: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    *,
    tol: float = 1e-8,
    max_iter: int = 100,
    scale: bool = False,
    center: bool = True,
    reference: str = "first",
    backward: str = gpa_modes.DEFAULT,
) -> GPAResult:
    r"""Aligns every frame of each sequence to the sequence's mean shape.

    Args:
        S: (..., F, P, D) sequences of F frames of P >= D points (rows), any D >= 2; any
            leading batch dims. D = 2 (landmarks, keypoints) and D = 3 run the fused C++
            kernel (2-D with a closed-form rotation per frame); any other D runs the same
            algorithm in torch (procrustes.reference_gpa, with the polar factor of
            procrustes.polar_nd). For D != 3 the backward modes are one_step, unroll and
            implicit (prn and prn_vjp are a published 3-D method).
        weights: optional (..., F, P), non-negative. A zero weight is a mask (a point absent
            from a frame): it influences no output and gets exactly zero gradient (coordinates
            and weight), even where its coordinates are NaN or Inf; only its own ``aligned``
            is computed from them, as the frame's pose applied to the given point (so NaN where
            it is NaN), and never leaks elsewhere. ``reference="first"`` starts from 0 at points
            missing from frame 1; a point missing from every frame has ``mean`` 0. See
            docs/api.md, "Zero weights are masks".
        tol: relative stopping tolerance: stop when the mean squared change of the reference
            (per coordinate, over points present in some frame) is at most ``tol`` times the
            squared size of the sequence's data, sum_ip w_ip |x~_ip|^2 / (3 sum_ip w_ip) (the
            weighted mean squared centred coordinate), so that ``c * S`` runs the same
            iterations as ``S`` for any scale ``c``. For data of unit spread (size 1) it is
            the absolute test of earlier versions, the paper's 1e-8. ``tol=0`` always runs
            ``max_iter`` iterations.
        max_iter: iteration cap; a sequence that reaches it has ``converged = False``.
        scale: also fit per-frame scales (with Gower's constraint that the scaled frames keep
            the inputs' total sum of squares).
        center: centre each frame on its weighted centroid first (translations are then
            returned); with False, rotations are about the origin.
        reference: initial reference, ``"first"`` (frame 1, as PRN) or ``"mean"`` (plain mean).
        backward: how gradients are computed: a name in ``procrustes.gpa_modes.MODES``
            (docs/gpa.md tabulates what each supports):

@BACKWARD_MODES@

            A mode raises ValueError for an option it does not support, for weights that
            require grad where it gives them no gradient, NotImplementedError for forward-mode AD
            inputs it cannot differentiate, and RuntimeError where its gradient is differentiated
            again but it has no double backward.

    Returns:
        :class:`GPAResult`. Gauge: the free global rotation is fixed by ``rotations[..., 0] = I``
        (frame 1 is never rotated). A non-finite sequence (NaN or Inf at a point of non-zero
        weight, or in a weight) gives NaN outputs and ``converged = False`` without touching
        the others. Coordinates of any float64 magnitude (tested from 1e-150 to 1e150) give
        the same rotations and iterations, the other outputs scaled alike.
    """
    batch, mode = _validate(S, weights, tol, max_iter, reference, backward, scale, center)
    # Forward mode needs the differentiable path too: a dual input carries a tangent, not requires_grad.
    needs_grad = (torch.is_grad_enabled() and (S.requires_grad or (weights is not None and weights.requires_grad))
                  or _has_tangent(S) or _has_tangent(weights))
    if needs_grad:
        _refuse_unsupported_autograd(mode, S, weights)
    F, P, D = S.shape[-3], S.shape[-2], S.shape[-1]
    if D not in FUSED_DIMENSIONS and "vmap" in _active_transforms():
        raise NotImplementedError(
            f"gpa: points of dimension D={D} do not run under torch.func.vmap (their torch loop stops on "
            f"data-dependent tests); gpa is batched already: pass the vmapped dim as a leading batch dim")
    compute, out_dtype = compute_dtypes(S, weights)
    Sf = S.to(compute).expand(*batch, F, P, D).reshape(-1, F, P, D)
    wf = None if weights is None else weights.to(compute).expand(*batch, F, P).reshape(-1, F, P)
    options = gpa_modes.GPAOptions(float(tol), int(max_iter), bool(scale), bool(center), reference == "mean")
    with torch.no_grad():
        fixed_point = _fixed_point(Sf.detach(), None if wf is None else wf.detach(), options)
    outs = mode.backward(Sf, wf, fixed_point, options) if needs_grad else fixed_point
    aligned, R, t, s, mean, n_iter, converged = outs
    return GPAResult(
        aligned.reshape(*batch, F, P, D).to(out_dtype),
        R.reshape(*batch, F, D, D).to(out_dtype),
        t.reshape(*batch, F, D).to(out_dtype),
        s.reshape(*batch, F).to(out_dtype),
        mean.reshape(*batch, P, D).to(out_dtype),
        n_iter.reshape(batch),
        converged.reshape(batch),
    )


class GPALayer(nn.Module):
    """Parameter-free GPA layer: ``forward(S, weights=None)`` returns the aligned shapes
    (..., F, P, D); :meth:`result` returns the full :class:`GPAResult`. Options as :func:`gpa`."""

    def __init__(self, *, tol: float = 1e-8, max_iter: int = 100, scale: bool = False, center: bool = True,
                 reference: str = "first", backward: str = gpa_modes.DEFAULT):
        super().__init__()
        self.options = dict(tol=tol, max_iter=max_iter, scale=scale, center=center, reference=reference,
                            backward=backward)
        _validate(torch.zeros(1, 3, 3), None, tol, max_iter, reference, backward, scale, center)

    def result(self, S: torch.Tensor, weights: Optional[torch.Tensor] = None) -> GPAResult:
        return gpa(S, weights, **self.options)

    def forward(self, S: torch.Tensor, weights: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.result(S, weights).aligned

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())


if gpa.__doc__:  # None under python -OO
    gpa.__doc__ = gpa.__doc__.replace("@BACKWARD_MODES@", gpa_modes.describe(indent=" " * 12))
