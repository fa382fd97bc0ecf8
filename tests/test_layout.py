"""The saved-state layouts: procrustes/_layout.py against csrc/core/layout.h and against the
factors the serving kernels really write."""
import os
import re

import pytest
import torch

import procrustes
from procrustes import _layout, reference

HEADER = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "csrc", "core", "layout.h")


@pytest.mark.skipif(not os.path.exists(HEADER), reason="needs the C++ sources (a source checkout or the sdist)")
def test_row_counts_match_the_cpp_header():
    text = open(HEADER).read()
    rows = dict(re.findall(r"struct (\w+Factors) \{\s*static constexpr int kRows = (\d+);", text))
    assert {layout.name: str(layout.rows) for layout in _layout.LAYOUTS} == rows


def _data(seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(6, 8, 3, dtype=torch.float64, generator=g)
    Y = X @ reference.special_procrustes_svd(torch.randn(6, 3, 3, dtype=torch.float64, generator=g))[0].mT + 0.3
    w = torch.rand(6, 8, dtype=torch.float64, generator=g) + 0.2
    return X, Y, w


def test_kabsch_factors_hold_the_named_quantities():
    X, Y, w = _data()
    R, t, s, factors = torch.ops.procrustes.kabsch(X, Y, w, True, False)
    L = _layout.KABSCH
    _, W, x_mean, y_mean, _, _, M, x_var = reference.weighted_moments(X, Y, w)
    torch.testing.assert_close(L.get(factors, "weight_sum"), W)
    torch.testing.assert_close(L.get(factors, "x_mean"), x_mean)
    torch.testing.assert_close(L.get(factors, "y_mean"), y_mean)
    torch.testing.assert_close(L.get(factors, "x_var"), x_var)
    V, sigma_p = L.get(factors, "V"), L.get(factors, "sigma_p")
    torch.testing.assert_close(V.mT @ V, torch.eye(3, dtype=V.dtype).expand_as(V), atol=1e-12, rtol=0)
    torch.testing.assert_close(sigma_p.abs(), torch.linalg.svdvals(M))
    # M V = U' diag(sigma'): with R = U' V^T that is M V = R V diag(sigma').
    torch.testing.assert_close(M @ V, R @ V * sigma_p[..., None, :], atol=1e-10, rtol=1e-10)


def test_step_factors_hold_the_named_quantities():
    X, _, w = _data(1)
    S = X.reshape(2, 3, 8, 3)
    w = w.reshape(2, 3, 8)
    mean = S.mean(1)
    *_, factors = torch.ops.procrustes.gpa_step(S, w, mean)
    c = (w[..., None] * S).sum(-2) / w.sum(-1)[..., None]
    torch.testing.assert_close(_layout.STEP.get(factors, "centroid"), c)
    torch.testing.assert_close(_layout.STEP.get(factors, "weight_sum"), w.sum(-1))


@pytest.mark.parametrize("layout", _layout.LAYOUTS, ids=lambda layout: layout.name)
def test_pack_and_get_round_trip(layout):
    factors = torch.randn(5, layout.rows, layout.width, dtype=torch.float64)
    for row in range(layout.rows):  # columns no field names are zero by definition
        if not any(isinstance(w, (int, slice)) and (w == row if isinstance(w, int) else w.start <= row < w.stop)
                   for w in layout.fields.values()):
            named = {w[1] for w in layout.fields.values() if isinstance(w, tuple) and w[0] == row}
            for col in set(range(layout.width)) - named:
                factors[:, row, col] = 0
    fields = {name: layout.get(factors, name) for name in layout.fields}
    assert torch.equal(layout.pack(**fields), factors)


def test_fakes_promise_the_kernels_shapes():
    X, Y, w = _data()
    with torch._subclasses.fake_tensor.FakeTensorMode() as mode:
        fake = torch.ops.procrustes.kabsch(mode.from_tensor(X), mode.from_tensor(Y), mode.from_tensor(w), False, False)
    real = torch.ops.procrustes.kabsch(X, Y, w, False, False)
    assert [tuple(f.shape) for f in fake] == [tuple(r.shape) for r in real]
    assert procrustes.backend() in ("cpp", "reference")


def test_step2d_factors_hold_the_named_quantities():
    X, _, w = _data(2)
    S = X[..., :2].reshape(2, 3, 8, 2)
    w = w.reshape(2, 3, 8)
    mean = S.mean(1) + 0.1
    *_, factors = torch.ops.procrustes.gpa_step(S, w, mean)
    L = _layout.STEP2D
    assert factors.shape == (2, 3, L.rows, L.width)
    c = (w[..., None] * S).sum(-2) / w.sum(-1)[..., None]
    C = torch.einsum("bfp,bpi,bfpj->bfij", w, mean, S - c[..., None, :])
    torch.testing.assert_close(L.get(factors, "centroid"), c)
    torch.testing.assert_close(L.get(factors, "weight_sum"), w.sum(-1))
    torch.testing.assert_close(L.get(factors, "C"), C)
    assert torch.equal(L.get(factors, "masked"), torch.zeros_like(w[..., 0]))
