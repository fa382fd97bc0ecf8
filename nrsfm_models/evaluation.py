"""Reconstructing whole sequences with a trained model, and scoring them.

Protocol (C3DPO's): the reconstruction lives in the camera frame, R_f S~_f, with the observed xy
of visible points in place of the reprojected ones; the model runs without the GPA layer. A
sequence is cut into windows that overlap by half and are given one depth sign, chained over
their shared frames without ground truth (stitching.py); each frame is taken from the window
where it is most central, so every frame is scored exactly once. Then each frame takes the
depth sign that a whole-sequence factorisation of the same tracks (BMM) gives it
(reference_signs.py). Where BMM cannot give one (too few points or frames), each
frame whose mirror image fits the sequence's GPA mean shape clearly better than itself is
mirrored instead (frame_signs.py). Neither uses ground truth.

Units: MPJPE and Stress in the normalised units of each frame's window (RMS of the visible 2-D
points 1), comparable across sequences; e3D and the Akhter/Dai metric are scale-free and are
computed in the data's own units. Every key names its metric (metrics.py).
"""
from __future__ import annotations

import numpy as np
import torch

from . import metrics, stitching
from .arrays import as_tensor
from .depth_spread import DEPTH_SPREAD_RULES, depth_norms, rescaled_depth, spread_factors
from .frame_signs import consistent_frame_signs
from .data import Sequence, fitting_dilation, windows_at
from .reference_signs import factorisation_signs

# how reconstruct_sequence gives each frame its depth sign (its docstring)
FRAME_SIGN_RULES = ("factorisation", "mean_shape", "none")
DEFAULT_FRAME_SIGNS = "factorisation"  # chosen on the development runs: protocol.sign_rules
DEFAULT_DEPTH_SPREAD = "none"  # chosen on the development runs: protocol.depth_spread_rules


def predict(model, W: torch.Tensor, mask: torch.Tensor) -> dict:
    """The model's raw output on (N, F, P, 2) windows, in eval mode and without the GPA layer."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return model(W, mask, with_gpa=False)
    finally:
        model.train(was_training)


def reconstruct(model, W: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(N, F, P, 2) windows -> (N, F, P, 3) camera-frame reconstructions (C3DPO protocol)."""
    return _observed_xy(predict(model, W, mask)["camera_shape"], W, mask)


def _observed_xy(camera_shape, W, mask):
    recon = camera_shape.clone()
    recon[..., :2] = torch.where(mask[..., None] > 0, W, recon[..., :2])
    return recon


def reconstruct_sequence(model, sequence: Sequence, window: int, device="cpu", overlap: bool = True,
                         frame_signs: str = DEFAULT_FRAME_SIGNS, dilation: int = 1,
                         depth_spread: str = DEFAULT_DEPTH_SPREAD) -> dict:
    """Every frame of ``sequence`` once: ``pred``/``gt`` (F, P, 3) normalised, ``scale`` (F,),
    ``mask`` (F, P); ``camera_shape`` (F, P, 3) the model's own reprojection (before the
    observed xy replace it), ``rotation`` (F, 3, 3) its cameras (camera_shape = shape R^T),
    ``W`` (F, P, 2) the normalised observations: the window normalisation is undone by
    ``x * scale + centroid`` with the frame's visible 2-D centroid; ``window_signs`` (N,) the
    depth sign given to each window.

    With ``overlap`` (the default) windows overlap by half and share one depth sign
    (stitching.py); without it they tile the sequence, plus one last window ending at the final
    frame, each with the sign the model gave it. With ``dilation`` d > 1 (a model trained on
    windows of frames d apart, data/windows.py) the sequence is reconstructed as d interleaved
    subsequences (frames r, r + d, ...), each as above, and the subsequences are then given one
    sign through their neighbouring frames (stitching.chained_residue_signs; ``residue_signs``
    (d,) in the result). d is lowered where the sequence is too short for windows of
    ``window`` frames d apart, or to 1 where one of the subsequences has no observed point;
    ``window`` itself is shortened where the sequence is shorter than it (the model takes
    windows of any length).

    ``frame_signs`` then gives every frame its own depth sign, without ground truth:
    ``"factorisation"`` (the default) the sign BMM's reconstruction of the same tracks gives it
    (reference_signs.factorisation_signs; with points missing, BMM sees each at the model's
    reprojection, reference_signs.MISSING), falling back to ``"mean_shape"`` where BMM cannot
    give one (too few points or frames, tracks no basis fits); ``"mean_shape"`` the sign that makes it fit
    the sequence's GPA mean shape (frame_signs.consistent_frame_signs); ``"none"`` the window
    chain's sign. ``frame_signs`` (F,) in the result holds the signs (all +1 for ``"none"``),
    ``frame_sign_rule`` the rule that gave them.

    ``depth_spread`` (depth_spread.DEPTH_SPREAD_RULES) finally scales each frame's depth about
    its mean to the magnitude of BMM's depth: ``"sequence"`` one factor for the whole sequence,
    ``"frame"`` one per frame, ``"none"`` (the default) the model's own depth; where BMM gave
    no reference the depth is kept. ``depth_factors`` (F,) in the result holds the factors,
    ``depth_spread_rule`` the rule applied."""
    _check_sign_rule(frame_signs)  # before the model runs
    _check_depth_rule(depth_spread)
    F = sequence.n_frames
    window = min(window, F)
    dilation = fitting_dilation(F, window, dilation)
    if not all(sequence.mask[r::dilation].any() for r in range(dilation)):
        dilation = 1  # a subsequence with nothing observed has no shape to chain a sign through
    if dilation == 1:
        result = _reconstruct_consecutive(model, sequence, window, device, overlap)
        result["residue_signs"] = torch.ones(1, dtype=torch.float64)
    else:
        parts = [_reconstruct_consecutive(model, _frames(sequence, slice(r, None, dilation)), window, device, overlap)
                 for r in range(dilation)]
        residue_signs = stitching.chained_residue_signs([p["camera_shape"] for p in parts], [p["mask"] for p in parts])
        parts = [stitching.mirror_where(p, torch.tensor(sign < 0).expand(p["mask"].shape[0]))
                 for p, sign in zip(parts, residue_signs.tolist())]
        result = {k: _interleave([p[k] for p in parts], F, dilation) for k in parts[0] if k != "window_signs"}
        result["window_signs"] = torch.cat([p["window_signs"] * s for p, s in zip(parts, residue_signs.tolist())])
        result["residue_signs"] = residue_signs
    result.setdefault("gt", None)
    return with_depth_spread(with_frame_signs(result, sequence, frame_signs), sequence, depth_spread)


def with_frame_signs(result: dict, sequence: Sequence, rule: str, margin: float = None, missing: str = None,
                     unsure: str = None) -> dict:
    """``result`` (reconstruct_sequence's, with ``frame_signs="none"``) with each frame given
    its depth sign by ``rule`` (reconstruct_sequence); ``margin`` that rule's margin (default
    its module's: reference_signs.MARGIN, frame_signs.MARGIN); ``missing`` what BMM sees
    where points are missing (reference_signs.MISSING_POLICIES; default reference_signs.MISSING);
    ``unsure`` what a frame within the margin of BMM gets (reference_signs.UNSURE_POLICIES;
    default reference_signs.UNSURE)."""
    _check_sign_rule(rule)
    options = {} if margin is None else {"margin": margin}
    per_frame, reference = torch.ones(result["pred"].shape[0], dtype=torch.float64), None
    if rule == "factorisation":
        reference = _bmm_reference(result, sequence, missing=missing, unsure=unsure, **options)
        if reference is None:
            rule = "mean_shape"
        else:
            per_frame = reference.signs
    if rule == "mean_shape":
        # in the data's units: frames owned by different windows carry different window scales
        in_units = result["pred"].double() * result["scale"].double()[:, None, None]
        per_frame = consistent_frame_signs(in_units, result["mask"], **options).signs
    out = stitching.mirror_where(result, per_frame < 0)
    out["frame_signs"], out["frame_sign_rule"], out["frame_sign_reference"] = per_frame, rule, reference
    return out


def with_depth_spread(result: dict, sequence: Sequence, rule: str) -> dict:
    """``result`` (with_frame_signs's) with each frame's depth scaled by ``rule``
    (reconstruct_sequence's ``depth_spread``) to BMM's depth magnitude. BMM's reconstruction
    is the frame signs' reference where they came from it, else it is computed here; where BMM
    cannot give one, the depth is kept and ``depth_spread_rule`` says ``"none"``.
    ``bmm_depth_ratio`` is the sequence's factor, BMM's depth magnitude over the model's,
    wherever BMM gave a reference, whatever the rule (NaN otherwise): a diagnostic that
    ``nrsfm reconstruct`` prints."""
    _check_depth_rule(rule)
    F = result["pred"].shape[0]
    out = dict(result, depth_factors=torch.ones(F, dtype=torch.float64), depth_spread_rule="none",
               bmm_depth_ratio=float("nan"))
    reference = result.get("frame_sign_reference")
    if reference is None and rule != "none":
        reference = _bmm_reference(result, sequence)
    if reference is None:
        return out
    scale = result["scale"].double()[:, None, None]
    ours = depth_norms(result["pred"].double() * scale, reference.compared)
    out["bmm_depth_ratio"] = float(spread_factors(ours, reference.spread, "sequence")[0])
    if rule == "none":
        return out
    factors = spread_factors(ours, reference.spread, rule)
    out["pred"] = rescaled_depth(result["pred"], result["mask"], factors)
    out["depth_factors"], out["depth_spread_rule"] = factors, rule
    return out


def _bmm_reference(result: dict, sequence: Sequence, **options):
    """reference_signs.factorisation_signs for a reconstruction (None where BMM cannot give one)."""
    complete = bool(result["mask"].bool().all())  # nothing to fill: skip the reprojection's undo
    return factorisation_signs(result["pred"], result["mask"], sequence.W,
                               reprojection=None if complete else reprojection_in_units(result, sequence), **options)


def reprojection_in_units(result: dict, sequence: Sequence) -> np.ndarray:
    """(F, P, 2) the model's reprojection of every point (``result``: reconstruct_sequence's) in
    the units of ``sequence.W``: shifted per frame onto the observed points (the network has no
    translation output, so its reprojection is centred on them only as far as its loss got
    it), then the window normalisation undone with each frame's scale and visible 2-D centroid
    (a frame with no visible point keeps centroid 0; BMM centres every frame anyway)."""
    W = as_tensor(sequence.W, dtype=torch.float64)
    visible = as_tensor(sequence.mask).double()[..., None]
    seen = visible.sum(1).clamp_min(1.0)
    centroid = (W * visible).sum(1) / seen
    xy = result["camera_shape"][..., :2].double()
    offset = ((result["W"].double() - xy) * visible).sum(1) / seen
    return ((xy + offset[:, None]) * result["scale"].double()[:, None, None] + centroid[:, None]).numpy()


def frame_signs_summary(result: dict, requested: str = DEFAULT_FRAME_SIGNS) -> str:
    """One line on how ``result`` (reconstruct_sequence's) got its per-frame depth signs: the
    rule, BMM's basis size, convergence and agreement with the model where it was the
    reference, and why it was not where the rule fell back."""
    rule, signs = result["frame_sign_rule"], result["frame_signs"]
    flipped = f"{int((signs < 0).sum())} of {len(signs)} frames flipped"
    if rule == "none":
        return f"depth signs: the window chain's (--frame-signs none){_depth_summary(result)}"
    if rule == "mean_shape":
        why = (" (BMM gave no reference: too few points or frames, or no basis fits)"
               if requested == "factorisation" else "")
        return f"depth signs: from the sequence's GPA mean shape{why}; {flipped}{_depth_summary(result)}"
    ref = result["frame_sign_reference"]
    agreement = float(ref.correlation.abs().nanmedian())
    converged = "converged" if ref.converged else "did NOT converge, so its signs may be wrong (--frame-signs mean_shape)"
    if ref.filled:
        points = f"{int(ref.points.sum())} points, {ref.filled} missing positions at the model's reprojection"
    elif ref.missing == "common":
        points = f"the {int(ref.points.sum())} points seen in every frame"
    else:
        points = f"{int(ref.points.sum())} points"
    return (f"depth signs: from BMM on {points} (K = {ref.K}, {converged}; "
            f"median |depth correlation| with the model {agreement:.2f}); {flipped}{_depth_summary(result)}")


def _depth_summary(result: dict) -> str:
    rule, factors = result.get("depth_spread_rule", "none"), result.get("depth_factors")
    if rule == "sequence":
        return f"; depth scaled by {float(factors[0]):.3g} to BMM's magnitude"
    if rule == "frame":
        return f"; depth scaled to BMM's magnitude frame by frame (factors {float(factors.min()):.3g}-{float(factors.max()):.3g})"
    ratio = result.get("bmm_depth_ratio", float("nan"))
    if not np.isfinite(ratio):
        return ""
    # a diagnostic only: BMM flattens depth where the camera turns little (depth_spread.py)
    return f"; BMM's depth is {ratio:.3g} times the model's (--depth-spread sequence would scale to it)"


def _check_depth_rule(rule) -> None:
    if rule not in DEPTH_SPREAD_RULES:
        raise ValueError(f"reconstruct_sequence: depth_spread must be one of {', '.join(DEPTH_SPREAD_RULES)}; "
                         f"got {rule!r}")


def _check_sign_rule(rule) -> None:
    if rule not in FRAME_SIGN_RULES:
        raise ValueError(f"reconstruct_sequence: frame_signs must be one of {', '.join(FRAME_SIGN_RULES)}; got {rule!r}")


def _reconstruct_consecutive(model, sequence: Sequence, window: int, device, overlap: bool) -> dict:
    """reconstruct_sequence's windows of consecutive frames, chained to one sign, stitched."""
    F = sequence.n_frames
    stride = max(1, window // 2) if overlap else window
    starts = stitching.window_starts(F, window, stride)
    windows = windows_at(sequence, window, starts)
    W, mask, S, scale = windows.W, windows.mask, windows.S, windows.scale
    out = {k: v.cpu() for k, v in predict(model, W.to(device), mask.to(device)).items() if k in ("camera_shape", "rotation")}
    windowed = {"pred": _observed_xy(out["camera_shape"], W, mask), "camera_shape": out["camera_shape"],
                "W": W, "mask": mask, "scale": scale[:, None].expand(-1, window)}
    if "rotation" in out:
        windowed["rotation"] = out["rotation"]
    if S is not None:
        windowed["gt"] = S
    signs = stitching.chained_signs(out["camera_shape"], mask, starts) if overlap else torch.ones(len(starts))
    result = stitching.stitch(stitching.mirror_windows(windowed, signs), F, starts)
    result["window_signs"] = signs
    return result


def _frames(sequence: Sequence, frames: slice) -> Sequence:
    """The sequence restricted to ``frames`` (tracks, mask and ground truth)."""
    S = None if sequence.S is None else sequence.S[frames]
    return Sequence(f"{sequence.name}[{frames.start}::{frames.step}]", sequence.W[frames], sequence.mask[frames], S)


def _interleave(parts: list, n_frames: int, dilation: int) -> torch.Tensor:
    """(F, ...) from the d tensors of frames r, r + d, ... (r = 0 .. d - 1)."""
    out = parts[0].new_empty((n_frames,) + tuple(parts[0].shape[1:]))
    for r, part in enumerate(parts):
        out[r::dilation] = part
    return out


def reprojection(recon: dict) -> torch.Tensor:
    """Per frame: the mean distance over the visible points between the observation and the
    model's reprojection, in normalised units (F,) (NaN for a frame without visible points)."""
    err = (recon["W"] - recon["camera_shape"][..., :2]).norm(dim=-1).double()
    mask = recon["mask"].double()
    return (err * mask).sum(-1) / mask.sum(-1)


def score(recon: dict, sequence: Sequence) -> dict:
    """All metrics of one reconstructed sequence: the reprojection error always, the 3-D ones
    where the sequence has ground truth."""
    per_frame = reprojection(recon)
    result = {"reprojection": float(per_frame[per_frame.isfinite()].mean())}
    if recon["gt"] is None:
        return result
    pred, gt, mask = recon["pred"], recon["gt"], recon["mask"]
    scale = recon["scale"][:, None, None].double()
    pred_units, gt_units = pred.double() * scale, gt.double() * scale
    result |= {
        "mpjpe_best_flip": metrics.mpjpe_best_flip(pred, gt, mask),
        "stress": metrics.stress(pred, gt, mask),
        "e3d_none": metrics.e3d(pred_units, gt_units, "none", mask),
        "e3d_flip": metrics.e3d(pred_units, gt_units, "flip", mask),
        "e3d_rotation": metrics.e3d(pred_units, gt_units, "rotation", mask),
        "e3d_orthogonal": metrics.e3d(pred_units, gt_units, "orthogonal", mask),
        "mirrored_fraction": metrics.mirrored_frames(pred, gt, mask).double().mean().item(),
    }
    if bool((mask > 0).all()):  # the Akhter/Dai metric has no notion of missing points
        result["akhter_error"] = metrics.akhter_error(pred_units, gt_units)
    return result


def zero_depth_error(sequence: Sequence) -> float:
    """The Akhter/Dai error of the trivial reconstruction that keeps the observed x, y and sets
    every depth to 0 (camera frame): a floor any method must beat to have recovered depth at
    all. NaN without complete ground truth."""
    if sequence.S is None or not bool(sequence.mask.all()):
        return float("nan")
    flat = np.concatenate([sequence.W, np.zeros(sequence.W.shape[:2] + (1,))], -1)
    return metrics.akhter_error(flat, sequence.S)


def reference_scores(sequence: Sequence) -> dict:
    """The same metrics for Akhter et al.'s own reconstruction (``Shat``) where the file has one
    (Shat lives in the world frame, so it is scored against the world-frame ground truth), and
    the zero-depth floor (``zero_depth_akhter_error``) wherever the ground truth is complete."""
    scores = {}
    zero = zero_depth_error(sequence)
    if np.isfinite(zero):
        scores["zero_depth_akhter_error"] = zero
    shat, world = sequence.extras.get("S_akhter_recon"), sequence.extras.get("S_world")
    if shat is None or world is None:
        return scores
    return {**scores, "akhter_recon_e3d_none": metrics.e3d(shat, world, "none"),
            "akhter_recon_e3d_rotation": metrics.e3d(shat, world, "rotation"),
            "akhter_recon_e3d_orthogonal": metrics.e3d(shat, world, "orthogonal"),
            "akhter_recon_akhter_error": metrics.akhter_error(shat, world)}


def evaluate(model, sequences, window: int, device="cpu", frame_signs: str = DEFAULT_FRAME_SIGNS,
             dilation: int = 1, depth_spread: str = DEFAULT_DEPTH_SPREAD) -> dict:
    """{sequence name: metrics}, plus "mean" over sequences when there are several.
    ``frame_signs``, ``dilation``, ``depth_spread``: see reconstruct_sequence (``"none"``: to
    measure what the per-frame signs or the depth's magnitude change)."""
    results = {}
    for seq in sequences:
        recon = reconstruct_sequence(model, seq, window, device, frame_signs=frame_signs, dilation=dilation,
                                     depth_spread=depth_spread)
        results[seq.name] = score(recon, seq)
    if len(results) > 1:
        keys = set.intersection(*(set(r) for r in results.values()))
        results["mean"] = {k: float(np.mean([r[k] for r in results.values()])) for k in sorted(keys)}
    return results


def report(model, sequences, window: int, device="cpu", dilation: int = 1,
           frame_signs: str = DEFAULT_FRAME_SIGNS, depth_spread: str = DEFAULT_DEPTH_SPREAD) -> dict:
    """What a run reports: ``per_sequence`` metrics (evaluate) and, where the files have one,
    the ``reference`` scores of Akhter et al.'s own reconstruction."""
    references = {s.name: reference_scores(s) for s in sequences}
    return {"per_sequence": evaluate(model, sequences, window, device, frame_signs, dilation, depth_spread),
            "reference": {name: r for name, r in references.items() if r}}
