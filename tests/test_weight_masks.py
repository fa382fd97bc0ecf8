"""A zero weight is a mask (docs/api.md): a point of weight exactly 0 influences no output and
no gradient, even where its coordinates are NaN, Inf or huge; its own gradients (coordinates
and weight) are exactly 0; only its per-point outputs (GPA's and gpa_step's ``aligned``) are
computed from its coordinates, and those never leak into other points, frames or items.

Checked for the kabsch op, gpa_step, the fused gpa op and every GPA backward mode, on the
compiled kernels and on the reference kernels, all in float64:

* poison (NaN, +-Inf, 1e300) at the masked points gives bitwise the same outputs and gradients
  as finite garbage there, and the gradients there are exactly 0;
* masking equals deleting, where deleting is expressible (a point masked in every frame, a
  whole frame, kabsch points item by item);
* compiled and reference kernels agree on poisoned inputs.
"""
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import procrustes
from procrustes import gpa_modes, reference_gpa
from procrustes.ops import gpa as gpa_op
from procrustes.ops import gpa_step as gpa_step_op
from procrustes.ops import kabsch as kabsch_op
from procrustes.testing import gpa_sequences, point_pairs

F64 = torch.float64
POISONS = ("nan", "inf", "-inf", "huge")
WEIGHTED_MODES = [name for name, mode in gpa_modes.MODES.items() if mode.weights]


def poison(x, keep, kind, seed=0):
    """x (..., P, 3) with the points where keep (..., P) is False set to `kind`: a poison, or
    "garbage" (finite values of ordinary size, the baseline the poisons must match)."""
    g = torch.Generator().manual_seed(seed)
    if kind == "garbage":
        bad = 50.0 * torch.randn(x.shape, dtype=x.dtype, generator=g)
    else:
        value = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf"), "huge": 1e300}[kind]
        bad = torch.full_like(x, value)
        if kind == "huge":  # signs and sizes that would overflow any product
            bad = bad * torch.randn(x.shape, dtype=x.dtype, generator=g).sign()
    return torch.where(keep[..., None], x, bad)


def random_keep(shape, seed, fraction=0.3, min_kept=3):
    """A random mask (True = weight kept) with at least `min_kept` points kept per set."""
    g = torch.Generator().manual_seed(seed)
    score = torch.rand(shape, generator=g)
    keep = score >= fraction
    top = score.topk(min_kept, dim=-1).indices
    return keep | torch.zeros_like(keep).scatter_(-1, top, True)


def assert_same(a, b):
    """Bitwise equal (NaN where NaN): masked points add exact zeros, whatever they hold."""
    assert a.shape == b.shape
    assert torch.equal(torch.isnan(a), torch.isnan(b))
    assert torch.equal(torch.nan_to_num(a, nan=0.0), torch.nan_to_num(b, nan=0.0)), (a - b).abs().nan_to_num().max()


# ---------------------------------------------------------------------------------------------
# kabsch
# ---------------------------------------------------------------------------------------------
def _kabsch_inputs(seed, B=4, P=9):
    X, Y = point_pairs(B, P, noise=0.2, seed=seed)
    keep = random_keep((B, P), seed, min_kept=4)  # 3 points are coplanar: a reflection would be free
    w = torch.rand(B, P, dtype=F64, generator=torch.Generator().manual_seed(seed + 1)) + 0.5
    return X, Y, w * keep, keep


def _kabsch_grads(X, Y, w, scale, seed=0):
    X, Y, w = (t.clone().requires_grad_() for t in (X, Y, w))
    R, t, s = procrustes.kabsch(X, Y, w, scale=scale)
    g = torch.Generator().manual_seed(seed)
    loss = sum((o * torch.randn(o.shape, dtype=F64, generator=g)).sum() for o in (R, t, s))
    return (R, t, s), torch.autograd.grad(loss, (X, Y, w))


@pytest.mark.parametrize("kind", POISONS)
@pytest.mark.parametrize("scale", [False, True])
def test_kabsch_poison_equals_garbage_and_masked_gradients_are_zero(kind, scale):
    X, Y, w, keep = _kabsch_inputs(1)
    clean_out, clean_grads = _kabsch_grads(poison(X, keep, "garbage"), poison(Y, keep, "garbage", 1), w, scale)
    out, grads = _kabsch_grads(poison(X, keep, kind), poison(Y, keep, kind, 1), w, scale)
    for a, b in zip(out + grads, clean_out + clean_grads):
        assert_same(a, b)
    for g in grads:
        assert torch.isfinite(g).all()
    gX, gY, gw = grads
    assert (gX[~keep] == 0).all() and (gY[~keep] == 0).all() and (gw[~keep] == 0).all()


@pytest.mark.parametrize("scale", [False, True])
def test_kabsch_mask_equals_deletion(scale):
    X, Y, w, keep = _kabsch_inputs(2)
    out, grads = _kabsch_grads(poison(X, keep, "nan"), poison(Y, keep, "inf"), w, scale)
    for b in range(X.shape[0]):
        k = keep[b]
        ref_out, ref_grads = _kabsch_grads(X[b, k][None], Y[b, k][None], w[b, k][None], scale)
        # the same loss: the random cotangents are drawn per output, so compare the outputs and
        # the gradients of each output separately
        for a, r in zip(out, ref_out):
            torch.testing.assert_close(a[b], r[0], atol=1e-12, rtol=1e-12)
        for o in range(3):
            Xb, Yb, wb = (t[b, k][None].clone().requires_grad_() for t in (X, Y, w))
            got = torch.autograd.grad(procrustes.kabsch(Xb, Yb, wb, scale=scale)[o].sum(), (Xb, Yb, wb))
            Xm, Ym, wm = (t.clone().requires_grad_() for t in (poison(X, keep, "nan"), poison(Y, keep, "nan"), w))
            full = torch.autograd.grad(procrustes.kabsch(Xm, Ym, wm, scale=scale)[o][b].sum(), (Xm, Ym, wm))
            for f, g in zip(full, got):
                torch.testing.assert_close(f[b, k], g[0], atol=1e-10, rtol=1e-10)
                assert (f[b, ~k] == 0).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(POISONS), st.booleans(), st.booleans(), st.integers(4, 12))
def test_kabsch_compiled_and_reference_kernels_agree_on_poisoned_inputs(seed, kind, scale, reflection, P):
    X, Y, w, keep = _kabsch_inputs(seed, B=3, P=P)
    Xp, Yp = poison(X, keep, kind, seed), poison(Y, keep, kind, seed + 1)
    ours = torch.ops.procrustes.kabsch(Xp, Yp, w, scale, reflection)
    ref = kabsch_op.reference_kernel(Xp, Yp, w, scale, reflection)
    for a, b in zip(ours[:3], ref[:3]):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    g = torch.Generator().manual_seed(seed)
    grads = [torch.randn(o.shape, dtype=F64, generator=g) for o in ours[:3]]
    R, _, s, factors = ours
    kernel = torch.ops.procrustes.kabsch_backward(*grads, Xp, Yp, w, R, s, factors, scale, reflection)
    twin = kabsch_op.reference_backward_kernel(*grads, Xp, Yp, w, R, s, factors, scale, reflection)
    for a, b in zip(kernel, twin):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    assert (kernel[0][~keep] == 0).all() and (kernel[1][~keep] == 0).all() and (kernel[2][~keep] == 0).all()
    assert (twin[0][~keep] == 0).all() and (twin[1][~keep] == 0).all() and (twin[2][~keep] == 0).all()


def test_kabsch_double_backward_ignores_masked_points():
    X, Y, w, keep = _kabsch_inputs(3)

    def second(kind):
        Xp, Yp, wp = (t.clone().requires_grad_() for t in (poison(X, keep, kind), poison(Y, keep, kind, 1), w))
        R, t, s = procrustes.kabsch(Xp, Yp, wp, scale=True)
        gX, gY, gw = torch.autograd.grad(R.square().sum() + t.sum() + s.sum(), (Xp, Yp, wp), create_graph=True)
        return torch.autograd.grad((gX.square().sum() + gY.square().sum() + gw.square().sum()), (Xp, Yp, wp))

    clean, dirty = second("garbage"), second("nan")
    for a, b in zip(dirty, clean):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
        assert (a[~keep] == 0).all()


def test_kabsch_all_weights_zero_with_nan_points_is_the_empty_problem():
    X, Y = point_pairs(2, 5, seed=4)
    X[0], Y[0] = float("nan"), float("inf")
    w = torch.ones(2, 5, dtype=F64)
    w[0] = 0.0
    Xg, Yg, wg = (t.clone().requires_grad_() for t in (X, Y, w))
    R, t, s = procrustes.kabsch(Xg, Yg, wg, scale=True)
    torch.testing.assert_close(R[0], torch.eye(3, dtype=F64))
    assert (t[0] == 0).all() and s[0] == 1
    grads = torch.autograd.grad(R.sum() + t.sum() + s.sum(), (Xg, Yg, wg))
    for g in grads:
        assert (g[0] == 0).all() and torch.isfinite(g).all()


# ---------------------------------------------------------------------------------------------
# gpa_step
# ---------------------------------------------------------------------------------------------
def _step_inputs(seed, B=2, F=4, P=8):
    data = gpa_sequences(B, F, P, weights=True, missing=0.3, seed=seed)
    S, w = data.S, data.weights
    keep = w != 0
    mean = procrustes.gpa(S, w).mean
    return S, w, keep, mean


@pytest.mark.parametrize("kind", POISONS)
def test_gpa_step_poison_equals_garbage(kind):
    S, w, keep, mean = _step_inputs(5)
    never = ~keep.any(1)  # points masked in every frame: the reference there is masked too
    never[:, :2] = True
    w = w * ~never[:, None, :]
    keep = w != 0
    outs = {}
    for k in ("garbage", kind):
        Sp = poison(S, keep, k).requires_grad_()
        wp = w.clone().requires_grad_()
        mp = poison(mean, ~never, k, 3)
        aligned, R, t, _ = torch.ops.procrustes.gpa_step(Sp, wp, mp)
        g = torch.Generator().manual_seed(0)
        # the loss ignores the masked aligned points (zero cotangent there), as a masked loss does
        va = torch.randn(aligned.shape, dtype=F64, generator=g) * keep[..., None]
        loss = (torch.where(keep[..., None], aligned, 0.0) * va).sum()
        loss = loss + (R * torch.randn(R.shape, dtype=F64, generator=g)).sum()
        loss = loss + (t * torch.randn(t.shape, dtype=F64, generator=g)).sum()
        gS, gw = torch.autograd.grad(loss, (Sp, wp), create_graph=True)
        gg = torch.autograd.grad(gS.square().sum() + gw.square().sum(), (Sp, wp))
        outs[k] = (aligned, R, t, gS, gw) + gg
    for a, b in zip(outs[kind][1:], outs["garbage"][1:]):
        assert torch.isfinite(a).all()
        assert_same(a, b)
    aligned, clean = outs[kind][0], outs["garbage"][0]
    assert_same(aligned[keep], clean[keep])
    gS, gw, ggS, ggw = outs[kind][3:]
    assert (gS[~keep] == 0).all() and (gw[~keep] == 0).all() and (ggS[~keep] == 0).all() and (ggw[~keep] == 0).all()


def test_gpa_step_masked_aligned_is_the_pose_of_the_given_points():
    S, w, keep, mean = _step_inputs(6)
    Sp = poison(S, keep, "garbage")
    aligned, R, t, _ = torch.ops.procrustes.gpa_step(Sp, w, mean)
    torch.testing.assert_close(aligned, Sp @ R.mT + t[..., None, :], atol=1e-12, rtol=1e-12)
    aligned_nan, _, _, _ = torch.ops.procrustes.gpa_step(poison(S, keep, "nan"), w, mean)
    assert torch.isnan(aligned_nan[~keep]).all() and torch.isfinite(aligned_nan[keep]).all()


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(POISONS + ("garbage",)), st.booleans())
def test_gpa_step_compiled_twin_and_composite_agree_on_poisoned_inputs(seed, kind, use_masked_outputs):
    """With finite garbage, a loss may also use the masked points' aligned outputs: their
    cotangent then acts as usual (kernel = twin = autograd through the composite)."""
    S, w, keep, mean = _step_inputs(seed % 50 + 10, F=3, P=7)
    Sp = poison(S, keep, kind, seed)
    ours = torch.ops.procrustes.gpa_step(Sp, w, mean)
    ref = gpa_step_op.reference_kernel(Sp, w, mean)
    for a, b in zip(ours[1:3], ref[1:3]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(ours[0][keep], ref[0][keep], atol=1e-10, rtol=1e-10)
    g = torch.Generator().manual_seed(seed)
    ga, gR, gt = (torch.randn(o.shape, dtype=F64, generator=g) for o in ours[:3])
    if not (use_masked_outputs and kind == "garbage"):
        ga = ga * keep[..., None]
    aligned, R, t, factors = ours
    kernel = torch.ops.procrustes.gpa_step_backward(ga, gR, gt, Sp, w, mean, R, factors)
    twin = gpa_step_op.reference_backward_kernel(ga, gR, gt, Sp, w, mean, R, factors)
    Sg, wg = Sp.clone().requires_grad_(), w.clone().requires_grad_()
    composite = torch.autograd.grad(gpa_step_op.gpa_step_composite(Sg, wg, mean), (Sg, wg), (ga, gR, gt))
    for a, b, c in zip(kernel, twin, composite):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(a, c, atol=1e-8, rtol=1e-8)
    assert (kernel[1][~keep] == 0).all()
    if not use_masked_outputs or kind != "garbage":
        assert (kernel[0][~keep] == 0).all()


# ---------------------------------------------------------------------------------------------
# the fused gpa op and the backward modes
# ---------------------------------------------------------------------------------------------
GPA_OPTIONS = [dict(), dict(scale=True), dict(center=False), dict(reference="mean")]


def _options_of(mode, options):
    m = gpa_modes.MODES[mode]
    return (m.scale or not options.get("scale")) and (m.uncentered or options.get("center", True))


def _gpa_inputs(seed, B=3, F=5, P=8, missing=0.3):
    data = gpa_sequences(B, F, P, weights=True, missing=missing, seed=seed)
    return data.S, data.weights, data.weights != 0


def _gpa_loss_and_grads(S, w, keep, mode, options, seed=0, weight_grad=False, create_graph=False):
    Sg = S.clone().requires_grad_()
    wg = w.clone().requires_grad_(weight_grad)
    r = procrustes.gpa(Sg, wg, backward=mode, **options)
    g = torch.Generator().manual_seed(seed)
    loss = (torch.where(keep[..., None], r.aligned, 0.0) * torch.randn(r.aligned.shape, dtype=F64, generator=g)).sum()
    for field in gpa_modes.MODES[mode].differentiated_outputs(bool(options.get("scale"))):
        if field != "aligned":
            x = getattr(r, field)
            loss = loss + (x * torch.randn(x.shape, dtype=F64, generator=g)).sum()
    inputs = (Sg, wg) if weight_grad else (Sg,)
    return r, torch.autograd.grad(loss, inputs, create_graph=create_graph), inputs


@pytest.mark.parametrize("kind", POISONS)
@pytest.mark.parametrize("options", GPA_OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "plain")
def test_gpa_poison_equals_garbage_compiled_and_reference(kind, options):
    S, w, keep = _gpa_inputs(7)
    init_mean = options.get("reference") == "mean"
    args = (1e-10, 100, bool(options.get("scale")), options.get("center", True), init_mean)
    for run in (lambda s: torch.ops.procrustes.gpa(s, w, *args), lambda s: gpa_op.reference_kernel(s, w, *args)):
        clean, dirty = run(poison(S, keep, "garbage")), run(poison(S, keep, kind))
        assert_same(dirty[0][keep], clean[0][keep])
        for a, b in zip(dirty[1:], clean[1:]):
            assert_same(a, b)
        assert dirty[6].all() and torch.isfinite(dirty[1]).all() and torch.isfinite(dirty[4]).all()
    ours = torch.ops.procrustes.gpa(poison(S, keep, kind), w, *args)
    ref = gpa_op.reference_kernel(poison(S, keep, kind), w, *args)
    for a, b in zip(ours[1:5], ref[1:5]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(ours[0][keep], ref[0][keep], atol=1e-10, rtol=1e-10)
    assert torch.equal(ours[5], ref[5]) and torch.equal(ours[6], ref[6])


def test_gpa_masked_aligned_is_the_pose_of_the_given_points():
    S, w, keep = _gpa_inputs(8)
    for options in GPA_OPTIONS:
        Sp = poison(S, keep, "garbage")
        r = procrustes.gpa(Sp, w, **options)
        pose = r.scales[..., None, None] * (Sp @ r.rotations.mT) + r.translations[..., None, :]
        torch.testing.assert_close(r.aligned, pose, atol=1e-12, rtol=1e-12)
        r_nan = procrustes.gpa(poison(S, keep, "nan"), w, **options)
        assert torch.isnan(r_nan.aligned[~keep]).all() and torch.isfinite(r_nan.aligned[keep]).all()


@pytest.mark.parametrize("options", [dict(), dict(scale=True), dict(reference="mean")],
                         ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "plain")
def test_gpa_point_masked_in_every_frame_equals_deletion(options):
    S, w, _ = _gpa_inputs(9, missing=0.15)
    w[:, :, [2, 5]] = 0.0
    keep = w != 0
    kept = [p for p in range(S.shape[2]) if p not in (2, 5)]
    tight = dict(tol=1e-26, max_iter=3000)
    masked = procrustes.gpa(poison(S, keep, "nan"), w, **tight, **options)
    deleted = procrustes.gpa(S[:, :, kept], w[:, :, kept], **tight, **options)
    for field in ("rotations", "translations", "scales"):
        torch.testing.assert_close(getattr(masked, field), getattr(deleted, field), atol=1e-10, rtol=1e-10)
    seen = keep[:, :, kept]
    torch.testing.assert_close(masked.aligned[:, :, kept][seen], deleted.aligned[seen], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(masked.mean[:, kept], deleted.mean, atol=1e-10, rtol=1e-10)
    assert (masked.mean[:, [2, 5]] == 0).all()  # a point seen nowhere: mean 0 (the centroid)
    # the default tolerance too: the stopping test sees the same data, so the same iterations
    a, b = procrustes.gpa(poison(S, keep, "inf"), w, **options), procrustes.gpa(S[:, :, kept], w[:, :, kept], **options)
    assert torch.equal(a.n_iter, b.n_iter) and torch.equal(a.converged, b.converged)


@pytest.mark.parametrize("mode", WEIGHTED_MODES)
def test_gpa_fully_masked_frame_equals_deleting_it(mode):
    S, w, _ = _gpa_inputs(10, B=2, F=5, P=7, missing=0.2)
    w[:, 3] = 0.0
    keep = w != 0
    frames = [0, 1, 2, 4]
    tight = dict(tol=1e-26, max_iter=3000)
    g = torch.Generator().manual_seed(5)
    G = torch.randn(2, 4, 7, 3, dtype=F64, generator=g) * keep[:, frames, :, None]
    GR = torch.randn(2, 4, 3, 3, dtype=F64, generator=g)

    def run(s, weights, frame_index):
        x = s.clone().requires_grad_()
        r = procrustes.gpa(x, weights, backward=mode, **tight)
        aligned = torch.where(weights[..., None] != 0, r.aligned, 0.0)[:, frame_index]
        loss = (aligned * G).sum() + (r.rotations[:, frame_index] * GR).sum()
        return r, torch.autograd.grad(loss, x)[0]

    masked, g_masked = run(poison(S, keep, "nan"), w, frames)
    deleted, g_deleted = run(S[:, frames], w[:, frames], list(range(4)))
    torch.testing.assert_close(masked.rotations[:, frames], deleted.rotations, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(masked.mean, deleted.mean, atol=1e-10, rtol=1e-10)
    assert torch.equal(masked.n_iter, deleted.n_iter)
    assert (g_masked[:, 3] == 0).all() and torch.isfinite(g_masked).all()
    torch.testing.assert_close(g_masked[:, frames], g_deleted, atol=1e-8, rtol=1e-8)


@pytest.mark.parametrize("kind", POISONS)
@pytest.mark.parametrize("mode", WEIGHTED_MODES)
@pytest.mark.parametrize("options", GPA_OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "plain")
def test_gpa_mode_gradients_ignore_masked_points(mode, options, kind):
    if not _options_of(mode, options):
        pytest.skip(f"{mode} does not support {options}")
    S, w, keep = _gpa_inputs(11, B=2, F=4, P=7)
    weight_grad = gpa_modes.MODES[mode].weight_grad
    results = {}
    for k in ("garbage", kind):
        r, grads, _ = _gpa_loss_and_grads(poison(S, keep, k), w, keep, mode, options, weight_grad=weight_grad)
        results[k] = (r, grads)
    (r, grads), (r_clean, grads_clean) = results[kind], results["garbage"]
    for a, b in zip(grads, grads_clean):
        assert torch.isfinite(a).all()
        assert_same(a, b)
        assert (a[~keep] == 0).all()
    for field in ("rotations", "translations", "scales", "mean", "n_iter", "converged"):
        assert_same(getattr(r, field).double(), getattr(r_clean, field).double())


@pytest.mark.parametrize("mode", [name for name in WEIGHTED_MODES if gpa_modes.MODES[name].double_backward])
@pytest.mark.parametrize("options", [dict(), dict(scale=True), dict(center=False)],
                         ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "plain")
def test_gpa_double_backward_ignores_masked_points(mode, options):
    S, w, keep = _gpa_inputs(12, B=2, F=3, P=6)
    out = {}
    for k in ("garbage", "nan"):
        _, grads, inputs = _gpa_loss_and_grads(poison(S, keep, k), w, keep, mode, dict(options, tol=0.0, max_iter=3),
                                               weight_grad=True, create_graph=True)
        out[k] = torch.autograd.grad(sum(g.square().sum() for g in grads), inputs)
    for a, b in zip(out["nan"], out["garbage"]):
        assert torch.isfinite(a).all()
        assert_same(a, b)
        assert (a[~keep] == 0).all()


@pytest.mark.parametrize("mode", WEIGHTED_MODES)
def test_gpa_masked_outputs_that_are_used_get_their_gradient(mode):
    """With finite coordinates a loss may use the masked points' aligned outputs: the gradient
    is then that of aligned = s R x + t at those points too (checked against the unroll mode's
    autograd through the reference loop, which implements the same contract op by op)."""
    S, w, keep = _gpa_inputs(13, B=1, F=3, P=6)
    Sp = poison(S, keep, "garbage")
    G = torch.randn(Sp.shape, dtype=F64, generator=torch.Generator().manual_seed(3))
    tight = dict(tol=1e-26, max_iter=3000) if mode == "implicit" else dict(tol=0.0, max_iter=4)
    x = Sp.clone().requires_grad_()
    (ours,) = torch.autograd.grad((procrustes.gpa(x, w, backward=mode, **tight).aligned * G).sum(), x)
    assert (ours[~keep] != 0).all()
    if mode == "unroll":
        y = Sp.clone().requires_grad_()
        n = procrustes.gpa(Sp, w, **tight).n_iter
        loop = reference_gpa.gpa_loop(y, w, n_iter=n, polar=reference_gpa.svd_polar)
        (expected,) = torch.autograd.grad((loop[0] * G).sum(), y)
        torch.testing.assert_close(ours, expected, atol=1e-8, rtol=1e-8)
    if mode == "implicit":  # central differences of the tightly converged forward
        flat = Sp.reshape(-1)
        for k in torch.nonzero((~keep)[..., None].expand_as(Sp).reshape(-1))[:4, 0].tolist() + [0, 7]:
            e = torch.zeros_like(flat)
            e[k] = 1e-6
            f = lambda s: (procrustes.gpa(s.reshape(Sp.shape), w, **tight).aligned * G).sum()  # noqa: E731
            fd = (f(flat + e) - f(flat - e)) / 2e-6
            torch.testing.assert_close(ours.reshape(-1)[k], fd, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("mode", [name for name, m in gpa_modes.MODES.items() if not m.weights])
def test_modes_without_weights_refuse_them(mode):
    S, w, _ = _gpa_inputs(14)
    with pytest.raises(ValueError, match="supports"):
        procrustes.gpa(S, w, backward=mode)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(POISONS), st.sampled_from(range(len(GPA_OPTIONS))),
       st.integers(1, 5), st.integers(3, 9), st.floats(0.0, 0.6))
def test_gpa_compiled_and_reference_agree_on_poisoned_inputs(seed, kind, option, F, P, missing):
    options = GPA_OPTIONS[option]
    S, w, keep = _gpa_inputs(seed, B=2, F=F, P=P, missing=missing)
    args = (1e-12, 200, bool(options.get("scale")), options.get("center", True), options.get("reference") == "mean")
    Sp = poison(S, keep, kind, seed)
    ours = torch.ops.procrustes.gpa(Sp, w, *args)
    ref = gpa_op.reference_kernel(Sp, w, *args)
    for a, b in zip(ours[1:5], ref[1:5]):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(ours[0][keep], ref[0][keep], atol=1e-8, rtol=1e-8)
    assert torch.equal(ours[6], ref[6])
    clean = torch.ops.procrustes.gpa(poison(S, keep, "garbage", seed), w, *args)
    for a, b in zip(ours[1:], clean[1:]):
        assert_same(a.double(), b.double())


def test_nan_weight_still_poisons_only_its_item():
    """A NaN weight is not a zero weight: its item (and only it) is NaN, as any non-finite input."""
    X, Y, w, keep = _kabsch_inputs(15)
    w = w.clone()
    w[1, 0] = float("nan")
    R = procrustes.kabsch(X, Y, w).rotation
    assert torch.isnan(R[1]).all() and torch.isfinite(R[[0, 2, 3]]).all()
    S, ws, _ = _gpa_inputs(16)
    ws = ws.clone()
    ws[1, 0, 0] = float("nan")
    r = procrustes.gpa(S, ws)
    assert torch.isnan(r.rotations[1]).all() and torch.isfinite(r.rotations[[0, 2]]).all()
    assert not r.converged[1]


def test_testing_kabsch_objective_masks_too():
    from procrustes.testing import kabsch_objective

    X, Y, w, keep = _kabsch_inputs(17)
    R, t, s = procrustes.kabsch(X, Y, w)
    clean = kabsch_objective(X, Y, R, t, s, w)
    dirty = kabsch_objective(poison(X, keep, "nan"), poison(Y, keep, "inf"), R, t, s, w)
    assert torch.isfinite(dirty).all()
    torch.testing.assert_close(dirty, clean, atol=0, rtol=0)
