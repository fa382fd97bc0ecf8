"""Input builders, measures and gradient checks for testing and benchmarking code that uses
``procrustes`` (the library's own tests and benchmarks use them), in the spirit of
``torch.testing``.

Everything here is deterministic: a builder takes either ``seed=`` (an int; the default is
seed 0) or ``generator=`` (a CPU ``torch.Generator``, whose stream it advances), never both.
Values are drawn on the CPU in float64 and then cast to ``dtype`` and moved to ``device``, so
one seed gives the same data (up to rounding) in every dtype and on every device.

Seeded streams. With ``seed=k`` a builder draws its rotations from their own stream (seed k+1,
and k+2 for a second set) and everything else from seed k, so that the rotations depend only on
how many are drawn. With ``generator=g`` everything comes from g, in the order the docstring
lists. A term whose scale is 0 (no translation, say) is not drawn, so it does not advance the
stream.

Contents:

* rotations and matrices: :func:`random_rotations`, :func:`well_conditioned`;
* point sets: :func:`point_pairs` (Kabsch problems), :func:`gpa_sequences` (GPA problems, with
  optional weights and missing points);
* named degenerate inputs: :data:`MATRIX_FAMILIES` and :data:`POINT_FAMILIES`, dicts of
  name -> builder, each builder carrying the property it guarantees;
* measures: :func:`rotation_angle`, :func:`orthonormality_error`, :func:`kabsch_objective`,
  :func:`nuclear_norm` (the low-rank loss GPA gradients are tested with);
* checks: :func:`check_gradients` (gradcheck and gradgradcheck in float64),
  :func:`central_differences`, :func:`devices`.

This module imports only torch (no scipy or hypothesis).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, NamedTuple, Optional, Sequence, Union

import torch

__all__ = [
    "GPASequences",
    "GRADCHECK_TOLERANCES",
    "MATRIX_FAMILIES",
    "MatrixFamily",
    "POINT_FAMILIES",
    "PointFamily",
    "PointSet",
    "central_differences",
    "check_gradients",
    "devices",
    "generator",
    "gpa_sequences",
    "kabsch_objective",
    "nuclear_norm",
    "orthonormality_error",
    "point_pairs",
    "random_rotations",
    "rotation_angle",
    "well_conditioned",
]

Shape = Union[int, Sequence[int]]
_F64 = torch.float64


# ---------------------------------------------------------------------------------------------
# random streams
# ---------------------------------------------------------------------------------------------
def generator(seed: int) -> torch.Generator:
    """A CPU generator seeded with ``seed``."""
    return torch.Generator().manual_seed(seed)


def _stream(seed: Optional[int], gen: Optional[torch.Generator]) -> tuple[torch.Generator, Optional[int]]:
    """(the generator to draw from, the seed when seeded): seed 0 when neither is given."""
    if seed is not None and gen is not None:
        raise ValueError("pass seed= or generator=, not both")
    if gen is not None:
        return gen, None
    seed = 0 if seed is None else int(seed)
    return generator(seed), seed


def _shape(shape_or_n: Shape) -> tuple[int, ...]:
    return (int(shape_or_n),) if isinstance(shape_or_n, int) else tuple(int(n) for n in shape_or_n)


def _out(x: torch.Tensor, dtype, device) -> torch.Tensor:
    return x.to(dtype=dtype, device=device)


# ---------------------------------------------------------------------------------------------
# rotations and 3x3 matrices
# ---------------------------------------------------------------------------------------------
def random_rotations(shape_or_n: Shape, *, dtype: torch.dtype = _F64, device=None, seed: Optional[int] = None,
                     generator: Optional[torch.Generator] = None, method: str = "qr") -> torch.Tensor:
    """Haar-uniform random rotations, shape ``(*shape, 3, 3)`` (``(n, 3, 3)`` for an int).

    Guarantees: orthonormal and det = +1 to float64 rounding (about 1e-15) before the cast.

    method:
        ``"qr"`` (default): the QR factor of a Gaussian matrix, with the signs of R's diagonal
        moved into Q (which makes it Haar on O(3)) and Q negated where det Q = -1. Draws
        ``shape + (3, 3)`` normals.
        ``"quaternion"``: a normalised Gaussian quaternion turned into a matrix. Draws
        ``shape + (4,)`` normals.
    """
    gen, _ = _stream(seed, generator)
    shape = _shape(shape_or_n)
    if method == "qr":
        A = torch.randn(*shape, 3, 3, dtype=_F64, generator=gen)
        Q, Rq = torch.linalg.qr(A)
        Q = Q * torch.sign(torch.diagonal(Rq, dim1=-2, dim2=-1))[..., None, :]
        Q = torch.where(torch.linalg.det(Q)[..., None, None] < 0, -Q, Q)
    elif method == "quaternion":
        q = torch.randn(*shape, 4, generator=gen, dtype=_F64)
        w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
        rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
        Q = torch.stack(rows, -1).reshape(*shape, 3, 3)
    else:
        raise ValueError(f"method must be 'qr' or 'quaternion'; got {method!r}")
    return _out(Q, dtype, device)


def well_conditioned(shape_or_n: Shape, *, singular_values: Sequence[float] = (3.0, 2.0, 1.0), jitter: float = 0.1,
                     det_sign: float = 1.0, dtype: torch.dtype = _F64, device=None, seed: Optional[int] = None,
                     generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """3x3 matrices ``Q diag(s) W^T`` with random rotations Q, W and separated singular values,
    shape ``(*shape, 3, 3)``: the inputs ``gradcheck`` needs (the polar factor's derivative is
    smooth there).

    Guarantees: singular value i lies in ``[singular_values[i], singular_values[i] + jitter)``,
    so consecutive singular values differ by more than ``min gap - jitter`` (0.9 by default) and
    the smallest is at least ``singular_values[2]`` (1 by default); ``sign(det) = det_sign``.
    ``singular_values`` must be descending with gaps larger than ``jitter``.

    Draws: with ``seed=k``, s from seed k, Q from seed k+1, W from seed k+2; with ``generator``,
    Q, then W, then s.
    """
    base = [float(v) for v in singular_values]
    if len(base) != 3 or base[2] < 0 or any(base[i] - base[i + 1] <= jitter for i in range(2)):
        raise ValueError(f"singular_values must be 3 descending values >= 0 with gaps > jitter={jitter}; got {base}")
    if det_sign not in (1.0, -1.0):
        raise ValueError(f"det_sign must be +1 or -1; got {det_sign}")
    shape = _shape(shape_or_n)
    gen, seed = _stream(seed, generator)
    if seed is not None:
        Q = random_rotations(shape, seed=seed + 1)
        W = random_rotations(shape, seed=seed + 2)
    else:
        Q = random_rotations(shape, generator=gen)
        W = random_rotations(shape, generator=gen)
    s = torch.tensor(base, dtype=_F64) + jitter * torch.rand(*shape, 3, dtype=_F64, generator=gen)
    s[..., 2] *= det_sign
    return _out(Q @ torch.diag_embed(s) @ W.mT, dtype, device)


# ---------------------------------------------------------------------------------------------
# point sets
# ---------------------------------------------------------------------------------------------
def point_pairs(batch: Shape, P: int, *, noise: float = 0.3, spread: float = 2.0, offset: float = 1.0,
                translation: float = 5.0, dtype: torch.dtype = _F64, device=None, seed: Optional[int] = None,
                generator: Optional[torch.Generator] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Kabsch problems ``(X, Y)``, each ``(*batch, P, 3)``: ``Y = X R^T + t + noise``.

    ``X = spread * N(0, 1) + offset * N(0, 1)`` (a per-item offset of the point cloud), R a random
    rotation per item (:func:`random_rotations`), ``t = translation * N(0, 1)`` per item and
    ``noise * N(0, 1)`` per point. With ``noise=0`` the exact answer is (R, t).

    Guarantees: for ``P >= 3`` the points are in general position with probability one, so the
    problem has a unique solution; nothing else (a random cloud may be badly conditioned).

    Draws: X's points, X's offset, [R: seed k+1 or the generator], t, the noise.
    """
    shape = _shape(batch)
    gen, seed = _stream(seed, generator)
    X = torch.randn(*shape, P, 3, dtype=_F64, generator=gen) * spread
    if offset:
        X = X + offset * torch.randn(*shape, 1, 3, dtype=_F64, generator=gen)
    R = random_rotations(shape, seed=seed + 1) if seed is not None else random_rotations(shape, generator=gen)
    Y = X @ R.mT
    if translation:
        Y = Y + torch.randn(*shape, 1, 3, dtype=_F64, generator=gen) * translation
    if noise:
        Y = Y + noise * torch.randn(*shape, P, 3, dtype=_F64, generator=gen)
    return _out(X, dtype, device), _out(Y, dtype, device)


class GPASequences(NamedTuple):
    """What :func:`gpa_sequences` built: the input ``S`` and the parts it was made from."""

    S: torch.Tensor  # (B, F, P, 3): the observed sequences
    weights: Optional[torch.Tensor]  # (B, F, P) or None
    mean_shape: torch.Tensor  # (B, P, 3): the shared shape (zeros with shared_shape=False)
    rotations: torch.Tensor  # (B, F, 3, 3): the rotation applied to each frame
    translations: torch.Tensor  # (B, F, 3): the translation added to each frame (zeros with translation=0)


def gpa_sequences(B: int, F: int, P: int, *, deformation: float = 0.3, translation: float = 1.0,
                  shared_shape: bool = True, rotation_method: str = "qr", weights: bool = False,
                  weight_floor: float = 0.1, missing: float = 0.0, dtype: torch.dtype = _F64, device=None,
                  seed: Optional[int] = None, generator: Optional[torch.Generator] = None) -> GPASequences:
    """GPA problems: B sequences of F frames of P points, ``S (B, F, P, 3)``, each frame a
    deformed copy of the sequence's mean shape seen under its own rotation and translation::

        mean  = N(0, 1)                        (B, 1, P, 3); zero with shared_shape=False
        S     = (mean + deformation * N(0, 1)) @ R^T + translation * N(0, 1)   (R, t per frame)

    ``deformation`` is relative to the shape's unit scale; 0 makes every frame a rigid copy, so
    GPA recovers ``mean_shape`` exactly (up to the gauge). Rotations come from
    :func:`random_rotations` with ``method=rotation_method``.

    Weights: ``weights=True`` gives ``weight_floor + U(0, 1)`` per point (all positive);
    ``missing`` in [0, 1) zeroes that fraction of the (frame, point) weights at random (an
    occluded point), keeping at least 3 visible points in every frame. With ``weights=False``
    and ``missing > 0`` the weights are a 0/1 mask; with neither, ``weights`` is None.

    Draws: the mean shape (drawn even with shared_shape=False, so the stream does not depend on
    it), the deformation, [the rotations: seed k+1 or the generator], the translations, the
    weights, the missing-point scores.
    """
    if not 0.0 <= missing < 1.0:
        raise ValueError(f"missing must be in [0, 1); got {missing}")
    gen, seed = _stream(seed, generator)
    mean = torch.randn(B, 1, P, 3, dtype=_F64, generator=gen) * float(shared_shape)
    shapes = mean + deformation * torch.randn(B, F, P, 3, dtype=_F64, generator=gen)
    rot_kw = dict(seed=seed + 1) if seed is not None else dict(generator=gen)
    R = random_rotations((B, F), method=rotation_method, **rot_kw)
    S = shapes @ R.mT
    t = torch.zeros(B, F, 1, 3, dtype=_F64)
    if translation:
        t = translation * torch.randn(B, F, 1, 3, dtype=_F64, generator=gen)
        S = S + t
    w = None
    if weights:
        w = torch.rand(B, F, P, dtype=_F64, generator=gen) + weight_floor
    if missing:
        score = torch.rand(B, F, P, dtype=_F64, generator=gen)
        visible = score >= missing
        keep = torch.zeros_like(visible).scatter_(-1, score.topk(min(3, P), dim=-1).indices, True)
        mask = (visible | keep).to(_F64)
        w = mask if w is None else w * mask
    return GPASequences(
        S=_out(S, dtype, device).contiguous(),
        weights=None if w is None else _out(w, dtype, device),
        mean_shape=_out(mean[:, 0], dtype, device),
        rotations=_out(R, dtype, device),
        translations=_out(t[..., 0, :], dtype, device),
    )


# ---------------------------------------------------------------------------------------------
# named degenerate families
# ---------------------------------------------------------------------------------------------
def _family_rotation() -> torch.Tensor:
    """The fixed 'generic' rotation the families use (seed 42)."""
    return random_rotations(1, seed=42)[0]


def _cube() -> torch.Tensor:
    return torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)], dtype=_F64)


def _line(n: int = 7) -> torch.Tensor:
    t = torch.linspace(-2, 3, n, dtype=_F64)[:, None]
    return t * torch.tensor([[0.3, -1.0, 2.0]], dtype=_F64) + torch.tensor([[1.0, 2.0, 3.0]], dtype=_F64)


def _plane(n: int = 9) -> torch.Tensor:
    uv = torch.randn(n, 2, dtype=_F64, generator=generator(0))
    return torch.cat((uv, torch.zeros(n, 1, dtype=_F64)), -1) @ _family_rotation().mT


@dataclass(frozen=True)
class MatrixFamily:
    """A named 3x3 input: call it (``family(dtype=..., device=...)``) for the matrix.

    ``singular_values`` (descending) and ``det_sign`` (-1, 0 or +1; 0 = singular) are exact for
    the float64 matrix up to rounding; ``rank`` counts the nonzero singular values."""

    name: str
    singular_values: tuple[float, float, float]
    det_sign: int
    note: str
    make: Callable[[], torch.Tensor] = field(repr=False, compare=False)

    @property
    def rank(self) -> int:
        return sum(s > 0 for s in self.singular_values)

    def __call__(self, dtype: torch.dtype = _F64, device=None) -> torch.Tensor:
        return _out(self.make(), dtype, device)


class PointSet(NamedTuple):
    X: torch.Tensor  # (P, 3)
    Y: torch.Tensor  # (P, 3)
    weights: Optional[torch.Tensor]  # (P,) or None


@dataclass(frozen=True)
class PointFamily:
    """A named Kabsch input: call it (``family(dtype=..., device=...)``) for ``(X, Y, weights)``.

    ``rank`` is the exact rank of the (weighted, centred) cross-covariance
    ``H = sum_p w_p (y_p - ybar)(x_p - xbar)^T`` (rank <= 1 leaves a rotation free, so the
    optimum is not unique); ``det_sign`` is the sign of det H, 0 when H is singular (-1: the best
    orthogonal map is a reflection)."""

    name: str
    rank: int
    det_sign: int
    note: str
    make: Callable[[], tuple] = field(repr=False, compare=False)

    def __call__(self, dtype: torch.dtype = _F64, device=None) -> PointSet:
        X, Y, w = self.make()
        return PointSet(_out(X, dtype, device), _out(Y, dtype, device), None if w is None else _out(w, dtype, device))


def _one_hot_weights(P: int) -> torch.Tensor:
    w = torch.zeros(P, dtype=_F64)
    w[0] = 1.0
    return w


_RANK_ONE_SIGMA = math.sqrt(14.0 * 1.29)  # |(1, 2, 3)| |(0.5, -1, 0.2)|

_MATRIX_FAMILIES = (
    MatrixFamily("zero", (0.0, 0.0, 0.0), 0, "the zero matrix: every rotation is optimal (the op returns I)",
                 lambda: torch.zeros(3, 3, dtype=_F64)),
    MatrixFamily("identity", (1.0, 1.0, 1.0), 1, "triple singular value 1, already a rotation",
                 lambda: torch.eye(3, dtype=_F64)),
    MatrixFamily("rank_one", (_RANK_ONE_SIGMA, 0.0, 0.0), 0, "outer((1, 2, 3), (0.5, -1, 0.2)): rotation not unique",
                 lambda: torch.outer(torch.tensor([1.0, 2.0, 3.0], dtype=_F64),
                                     torch.tensor([0.5, -1.0, 0.2], dtype=_F64))),
    MatrixFamily("rank_two", (2.0, 1.0, 0.0), 0, "Q diag(2, 1, 0): one zero singular value, rotation still unique",
                 lambda: _family_rotation() @ torch.diag(torch.tensor([2.0, 1.0, 0.0], dtype=_F64))),
    MatrixFamily("reflection", (1.0, 1.0, 1.0), -1, "-I: det -1, triple singular value",
                 lambda: -torch.eye(3, dtype=_F64)),
    MatrixFamily("rank_two_negative_det_limit", (2.0, 1e-9, 1e-9), -1,
                 "Q diag(2, 1e-9, -1e-9): sigma'_2 + sigma'_3 = 0, where the rotation is undetermined",
                 lambda: _family_rotation() @ torch.diag(torch.tensor([2.0, 1e-9, -1e-9], dtype=_F64))),
    MatrixFamily("nearly_repeated", (2.0, 1.0 + 1e-9, 1.0), 1, "Q diag(1, 1 + 1e-9, 2) Q: a singular value gap of 1e-9",
                 lambda: _family_rotation() @ torch.diag(torch.tensor([1.0, 1.0 + 1e-9, 2.0], dtype=_F64))
                 @ _family_rotation()),
    MatrixFamily("triple_repeated", (3.0, 3.0, 3.0), 1, "3 Q: a scaled rotation, triple singular value",
                 lambda: 3.0 * _family_rotation()),
)

_POINT_FAMILIES = (
    PointFamily("identical_cube", 3, 1, "the cube's 8 corners onto themselves (triple singular value)",
                lambda: (_cube(), _cube(), None)),
    PointFamily("rotated_cube", 3, 1, "the cube onto a rotated copy (triple singular value)",
                lambda: (_cube(), _cube() @ _family_rotation().mT, None)),
    PointFamily("collinear", 1, 0, "7 points on a line, rotated and shifted: rotation about the line is free",
                lambda: (_line(), _line() @ _family_rotation().mT + 1.0, None)),
    PointFamily("coplanar", 2, 0, "9 points in a plane onto a rotated copy",
                lambda: (_plane(), _plane() @ _family_rotation().mT, None)),
    PointFamily("coplanar_mirrored", 2, 0, "9 points in a plane onto their mirror image (y negated)",
                lambda: (_plane(), _plane() * torch.tensor([1.0, -1.0, 1.0], dtype=_F64), None)),
    PointFamily("all_coincident", 0, 0, "6 copies of one point onto 6 copies of another",
                lambda: (torch.ones(6, 3, dtype=_F64), torch.full((6, 3), 2.0, dtype=_F64), None)),
    PointFamily("mirror_image", 3, -1, "a box with extents (1, 2, 3) onto its mirror image (z negated)",
                lambda: (_cube() * torch.tensor([1.0, 2.0, 3.0]), _cube() * torch.tensor([1.0, 2.0, -3.0]), None)),
    PointFamily("one_point_weighted", 0, 0, "the rotated cube with all weight on one point",
                lambda: (_cube(), _cube() @ _family_rotation().mT, _one_hot_weights(8))),
)

#: name -> :class:`MatrixFamily` (call it for the 3x3 float64 matrix).
MATRIX_FAMILIES: dict[str, MatrixFamily] = {f.name: f for f in _MATRIX_FAMILIES}
#: name -> :class:`PointFamily` (call it for ``(X, Y, weights)``, P x 3 each).
POINT_FAMILIES: dict[str, PointFamily] = {f.name: f for f in _POINT_FAMILIES}


# ---------------------------------------------------------------------------------------------
# measures
# ---------------------------------------------------------------------------------------------
def rotation_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad) between rotations, computed stably from the chordal distance."""
    chord = (R1.double() - R2.double()).flatten(-2).norm(dim=-1)
    return 2.0 * torch.asin((chord / (2.0 * math.sqrt(2.0))).clamp(max=1.0))


def orthonormality_error(R: torch.Tensor) -> torch.Tensor:
    """max |R^T R - I| per matrix, in float64."""
    eye = torch.eye(3, dtype=_F64, device=R.device)
    return (R.double().mT @ R.double() - eye).abs().amax((-2, -1))


def kabsch_objective(X, Y, R, t, s, weights=None) -> torch.Tensor:
    """sum_p w_p |s R x_p + t - y_p|^2, in float64. Zero weights are masks, as in the library:
    those points add exactly nothing, even where they are NaN or Inf."""
    X, Y, R, t, s = (a.double() for a in (X, Y, R, t, s))
    res = s[..., None, None] * (X @ R.mT) + t[..., None, :] - Y
    sq = res.square().sum(-1)
    if weights is None:
        return sq.sum(-1)
    return (weights.double() * torch.where(weights != 0, sq, torch.zeros_like(sq))).sum(-1)


def nuclear_norm(aligned: torch.Tensor) -> torch.Tensor:
    """Sum over the batch of the nuclear norm of each sequence as an F x 3P matrix (aligned is
    (B, F, P, 3)): the low-rank regulariser of NRSfM, a loss that depends on the rotations."""
    B, F, P, _ = aligned.shape
    return torch.linalg.matrix_norm(aligned.reshape(B, F, 3 * P), ord="nuc").sum()


# ---------------------------------------------------------------------------------------------
# checks
# ---------------------------------------------------------------------------------------------
#: The tolerances the library's gradient tests use: torch.autograd.gradcheck's defaults.
GRADCHECK_TOLERANCES = dict(eps=1e-6, atol=1e-5, rtol=1e-3)


def check_gradients(fn: Callable, inputs: Union[torch.Tensor, Iterable[torch.Tensor]], *, gradgrad: bool = True,
                    fast_mode: bool = True, check_batched_grad: bool = False, eps: float = GRADCHECK_TOLERANCES["eps"],
                    atol: float = GRADCHECK_TOLERANCES["atol"], rtol: float = GRADCHECK_TOLERANCES["rtol"],
                    nondet_tol: float = 0.0) -> bool:
    """``torch.autograd.gradcheck`` and (``gradgrad=True``) ``gradgradcheck`` of ``fn(*inputs)``
    in float64, with the given tolerances (default :data:`GRADCHECK_TOLERANCES`).

    Floating-point inputs that are not float64 are cast to float64 leaves (keeping their
    ``requires_grad``); float64 inputs are passed as they are. Raises ``GradcheckError``
    (``torch.autograd.gradcheck``'s, a RuntimeError) on a mismatch, returns True otherwise.
    Use well-separated inputs (e.g. :func:`well_conditioned`): finite differences with
    ``eps=1e-6`` are meaningless where the function has a kink.
    """
    if isinstance(inputs, torch.Tensor):
        inputs = (inputs,)
    cast = []
    for x in inputs:
        if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype != _F64:
            x = x.detach().to(_F64).requires_grad_(x.requires_grad)
        cast.append(x)
    inputs = tuple(cast)
    if not any(isinstance(x, torch.Tensor) and x.requires_grad for x in inputs):
        raise ValueError("check_gradients: no input requires grad")
    kw = dict(eps=eps, atol=atol, rtol=rtol, nondet_tol=nondet_tol, fast_mode=fast_mode,
              check_batched_grad=check_batched_grad)
    torch.autograd.gradcheck(fn, inputs, **kw)
    if gradgrad:
        torch.autograd.gradgradcheck(fn, inputs, **kw)
    return True


def central_differences(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, *, eps: float = 1e-6,
                        every: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """``(idx, d)``: central differences ``(fn(x + eps e_k) - fn(x - eps e_k)) / (2 eps)`` of a
    scalar ``fn`` for every ``every``-th entry k of the flattened x (``idx``), to compare with
    ``grad.reshape(-1)[idx]``. Costs ``2 len(idx)`` calls; use float64."""
    flat = x.reshape(-1)
    idx = torch.arange(0, flat.numel(), every)
    out = torch.empty(len(idx), dtype=x.dtype, device=x.device)
    for n, k in enumerate(idx):
        e = torch.zeros_like(flat)
        e[k] = eps
        out[n] = (fn((flat + e).reshape(x.shape)) - fn((flat - e).reshape(x.shape))) / (2 * eps)
    return idx, out


def devices() -> list[torch.device]:
    """The devices to test on: the CPU, and the current CUDA device when one is available."""
    return [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
