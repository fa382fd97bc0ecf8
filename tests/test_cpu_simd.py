"""The CPU kernels' lane vectors (csrc/core/lanes.h): the AVX2 build and the SSE2 baseline give
bit-identical results, and a result never depends on the other items of its group.

On a machine with AVX2 the default process runs the AVX2 kernel and a child process with
PROCRUSTES_CPU_SIMD=sse2 runs the baseline; elsewhere both run the baseline (and the test
still checks that the variable is harmless).
"""
import os
import subprocess
import sys

import pytest
import torch

import procrustes
from procrustes.testing import MATRIX_FAMILIES, point_pairs

pytestmark = pytest.mark.skipif(procrustes.backend() != "cpp", reason="needs the C++ extension")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def hard_matrices(dtype):
    """Random matrices mixed with every named family, rescaled over many binades, in an order
    that puts every kind of matrix beside every other in the kernels' groups."""
    g = torch.Generator().manual_seed(7)
    families = torch.stack([f(dtype=torch.float64) for f in MATRIX_FAMILIES.values()])
    M = torch.randn(997, 3, 3, generator=g, dtype=torch.float64)
    M[::3] = families[torch.arange(0, 997, 3) % len(families)]
    M[1::7] *= 2.0 ** torch.randint(-60, 60, (len(M[1::7]), 1, 1), generator=g).double()
    M[2::11, :, 2] = M[2::11, :, 0] * (1 + 1e-12)  # nearly rank two
    return M.to(dtype)


def outputs():
    """Every output of the ops whose forward uses the lane kernels (ordered dict of tensors)."""
    out = {}
    for dtype in (torch.float64, torch.float32):
        M = hard_matrices(dtype)
        for reflect in (False, True):
            R, factors = torch.ops.procrustes.special_procrustes(M, reflect)
            out[f"special_procrustes {dtype} {reflect} R"] = R
            out[f"special_procrustes {dtype} {reflect} factors"] = factors
        X, Y = point_pairs(301, 17, noise=0.5, seed=3, dtype=dtype)
        X[::5, :, 2] = 0  # planar
        for scale in (False, True):
            for i, t in enumerate(torch.ops.procrustes.kabsch(X, Y, None, scale, False)):
                out[f"kabsch {dtype} {scale} {i}"] = t
        S = torch.randn(3, 37, 17, 3, generator=torch.Generator().manual_seed(5), dtype=dtype)
        out[f"gpa {dtype}"] = procrustes.gpa(S).rotations
        out.update(kabsch_point_loop_outputs(dtype))
    return out


def kabsch_point_loop_outputs(dtype):
    """kabsch forward and backward with and without weights, where the AVX2 build runs the point
    loops across items (csrc/core/kabsch_lanes.h): P below, at and off a multiple of the loops'
    four-point steps, items holding zero weights (NaN at the masked points) beside plain ones,
    and batch sizes that leave partial groups."""
    out = {}
    g = torch.Generator().manual_seed(11)
    for P in (1, 3, 4, 17, 18):
        B = 23
        X, Y = point_pairs(B, P, noise=0.5, seed=P, dtype=dtype)
        w = torch.rand(B, P, generator=g, dtype=torch.float64).to(dtype)
        w[::3, 0] = 0  # a masked point in every third item...
        X[::3, 0] = float("nan")  # ...that holds NaN
        grads = [torch.randn(B, 3, 3, generator=g, dtype=torch.float64).to(dtype),
                 torch.randn(B, 3, generator=g, dtype=torch.float64).to(dtype),
                 torch.randn(B, generator=g, dtype=torch.float64).to(dtype)]
        for weights in (None, w):
            Xw = X if weights is not None else X.nan_to_num()
            for scale in (False, True):
                R, t, s, f = torch.ops.procrustes.kabsch(Xw, Y, weights, scale, False)
                key = f"kabsch {dtype} P={P} weighted={weights is not None} scale={scale}"
                for name, value in zip("R t s factors".split(), (R, t, s, f)):
                    out[f"{key} {name}"] = value
                back = torch.ops.procrustes.kabsch_backward(*grads, Xw, Y, weights, R, s, f, scale, False)
                for name, value in zip(("grad_X", "grad_Y", "grad_w"), back):
                    out[f"{key} {name}"] = value
    return out


def bits(t):
    return t.contiguous().view(torch.int64 if t.element_size() == 8 else torch.int32)


def test_sse2_and_default_builds_agree_bitwise(tmp_path):
    path = tmp_path / "sse2.pt"
    code = (
        "import sys, torch; sys.path.insert(0, sys.argv[2]); sys.path.insert(0, sys.argv[3]);"
        "torch.set_num_threads(1); import test_cpu_simd as t; torch.save(t.outputs(), sys.argv[1])"
    )
    env = dict(os.environ, PROCRUSTES_CPU_SIMD="sse2")
    subprocess.run([sys.executable, "-c", code, str(path), ROOT, os.path.join(ROOT, "tests")], env=env,
                   check=True)
    baseline = torch.load(path)
    default = outputs()
    assert baseline.keys() == default.keys()
    for name, value in default.items():
        assert torch.equal(bits(value), bits(baseline[name])), name


def test_results_do_not_depend_on_the_group():
    """Each matrix alone (its group padded with zeros) gives the bits it gives in the batch."""
    M = hard_matrices(torch.float64)
    R, factors = torch.ops.procrustes.special_procrustes(M, False)
    for i in (0, 1, 15, 16, 17, 500, 996):
        Ri, fi = torch.ops.procrustes.special_procrustes(M[i : i + 1], False)
        assert torch.equal(bits(Ri[0]), bits(R[i])) and torch.equal(bits(fi[0]), bits(factors[i])), i


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("P", [3, 17])
def test_kabsch_items_do_not_depend_on_their_group(dtype, P):
    """Each item alone gives the bits it gives in a batch, forward and backward, weighted or
    not, where its group's neighbours hold masks, NaN or other sizes of data."""
    g = torch.Generator().manual_seed(2)
    X, Y = point_pairs(13, P, noise=0.5, seed=4, dtype=dtype)
    X[1::4] *= 1e6
    w = torch.rand(13, P, generator=g, dtype=torch.float64).to(dtype)
    w[2::4, -1] = 0
    X[2::4, -1] = float("nan")
    grads = [torch.randn(13, 3, 3, generator=g, dtype=torch.float64).to(dtype),
             torch.randn(13, 3, generator=g, dtype=torch.float64).to(dtype),
             torch.randn(13, generator=g, dtype=torch.float64).to(dtype)]
    op = torch.ops.procrustes
    for weights in (None, w):
        Xw = X if weights is not None else X.nan_to_num()
        fwd = op.kabsch(Xw, Y, weights, True, False)
        bwd = op.kabsch_backward(*grads, Xw, Y, weights, fwd[0], fwd[2], fwd[3], True, False)
        for i in (0, 2, 3, 4, 12):
            one = slice(i, i + 1)
            wi = None if weights is None else weights[one]
            fwd_i = op.kabsch(Xw[one], Y[one], wi, True, False)
            bwd_i = op.kabsch_backward(*(gr[one] for gr in grads), Xw[one], Y[one], wi, fwd_i[0], fwd_i[2],
                                       fwd_i[3], True, False)
            for a, b in zip(fwd_i + bwd_i, fwd + bwd):
                if b.numel() == 0:
                    continue
                assert torch.equal(bits(a[0]), bits(b[i])), (i, weights is None)
