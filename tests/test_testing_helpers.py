"""procrustes.testing gives what its docstrings promise, and benchmarks/harness.py's timing,
environment, writer and memory-child helpers work on trivial functions (nothing here asserts
on speed)."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.autograd.gradcheck import GradcheckError

import procrustes
from procrustes import testing as T

REPO_ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# rotations and matrices
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["qr", "quaternion"])
@pytest.mark.parametrize("shape", [5, (2, 3), ()])
def test_random_rotations_are_rotations(method, shape):
    R = T.random_rotations(shape, seed=1, method=method)
    expected = ((shape,) if isinstance(shape, int) else shape) + (3, 3)
    assert R.shape == expected and R.dtype == torch.float64
    assert T.orthonormality_error(R).max() < 1e-12
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(expected[:-2], dtype=torch.float64), atol=1e-12, rtol=0)


@pytest.mark.parametrize("method", ["qr", "quaternion"])
def test_random_rotations_are_haar_in_the_mean(method):
    """E[R] = 0 for the uniform distribution on SO(3) (a proper-rotation bias would not be)."""
    R = T.random_rotations(20_000, seed=0, method=method)
    assert R.mean(0).abs().max() < 0.03


def test_random_rotations_streams_dtypes_and_devices():
    a = T.random_rotations(4, seed=7)
    torch.testing.assert_close(T.random_rotations(4, seed=7), a, atol=0, rtol=0)
    assert not torch.equal(T.random_rotations(4, seed=8), a)
    torch.testing.assert_close(T.random_rotations(4, seed=7, dtype=torch.float32), a.float(), atol=0, rtol=0)
    assert T.random_rotations(4).equal(T.random_rotations(4, seed=0))  # seed 0 by default
    g = T.generator(7)
    torch.testing.assert_close(T.random_rotations(4, generator=g), a, atol=0, rtol=0)
    assert not torch.equal(T.random_rotations(4, generator=g), a)  # the generator advanced
    # a batch shape draws the same stream as the flat count
    torch.testing.assert_close(T.random_rotations((2, 2), seed=7).reshape(4, 3, 3), a, atol=0, rtol=0)
    for device in T.devices():
        assert T.random_rotations(2, device=device).device.type == device.type
    with pytest.raises(ValueError, match="not both"):
        T.random_rotations(2, seed=1, generator=g)
    with pytest.raises(ValueError, match="method"):
        T.random_rotations(2, method="euler")


@pytest.mark.parametrize("det_sign", [1.0, -1.0])
@pytest.mark.parametrize("kwargs", [{}, dict(singular_values=(10.0, 5.0, 0.5), jitter=0.01), dict(seed=3),
                                    dict(generator=T.generator(3))])
def test_well_conditioned_singular_values_and_determinant(det_sign, kwargs):
    M = T.well_conditioned((4, 5), det_sign=det_sign, **kwargs)
    assert M.shape == (4, 5, 3, 3)
    base = torch.tensor(kwargs.get("singular_values", (3.0, 2.0, 1.0)), dtype=torch.float64)
    jitter = kwargs.get("jitter", 0.1)
    s = torch.linalg.svdvals(M)
    assert (s >= base - 1e-12).all() and (s < base + jitter + 1e-12).all()
    assert (torch.sign(torch.linalg.det(M)) == det_sign).all()


def test_well_conditioned_rejects_unseparated_values():
    with pytest.raises(ValueError, match="gaps > jitter"):
        T.well_conditioned(2, singular_values=(2.0, 1.95, 1.0))
    with pytest.raises(ValueError, match="det_sign"):
        T.well_conditioned(2, det_sign=0.5)


def test_seeded_streams_draw_rotations_from_seed_plus_one():
    """The documented convention the test-suite's data rely on."""
    torch.testing.assert_close(T.gpa_sequences(2, 3, 4, seed=5).rotations, T.random_rotations((2, 3), seed=6),
                               atol=0, rtol=0)
    W = T.random_rotations(3, seed=12)
    s = torch.linalg.svdvals(T.well_conditioned(3, seed=10))
    # W is the right singular basis (up to column signs): M W = Q diag(s) has columns of norm s
    torch.testing.assert_close((T.well_conditioned(3, seed=10) @ W).norm(dim=-2), s)


# ---------------------------------------------------------------------------------------------
# point sets
# ---------------------------------------------------------------------------------------------
def test_point_pairs_are_rigid_copies_without_noise():
    X, Y = T.point_pairs(6, 11, noise=0.0, seed=2)
    assert X.shape == Y.shape == (6, 11, 3)
    torch.testing.assert_close(torch.cdist(Y, Y), torch.cdist(X, X), atol=1e-10, rtol=0)
    Xn, Yn = T.point_pairs(6, 11, noise=0.5, seed=2)
    torch.testing.assert_close(Xn, X, atol=0, rtol=0)  # the noise is the last draw
    assert not torch.allclose(torch.cdist(Yn, Yn), torch.cdist(Xn, Xn), atol=1e-3)
    X32, _ = T.point_pairs(6, 11, seed=2, dtype=torch.float32)
    assert X32.dtype == torch.float32


def test_gpa_sequences_rigid_case_is_the_mean_shape_moved():
    seq = T.gpa_sequences(3, 5, 7, deformation=0.0, seed=1)
    assert seq.S.shape == (3, 5, 7, 3) and seq.weights is None
    assert seq.mean_shape.shape == (3, 7, 3) and seq.rotations.shape == (3, 5, 3, 3)
    assert seq.translations.shape == (3, 5, 3)
    recon = seq.mean_shape[:, None] @ seq.rotations.mT + seq.translations[..., None, :]
    torch.testing.assert_close(seq.S, recon, atol=1e-12, rtol=0)
    assert T.orthonormality_error(seq.rotations).max() < 1e-12
    # with deformation the frames differ from the moved mean shape by about that much
    deformed = T.gpa_sequences(3, 5, 7, deformation=0.3, seed=1)
    moved = deformed.mean_shape[:, None] @ deformed.rotations.mT + deformed.translations[..., None, :]
    assert 0.1 < (deformed.S - moved).square().mean().sqrt() < 0.5


def test_gpa_sequences_options():
    no_shared = T.gpa_sequences(2, 3, 4, shared_shape=False, translation=0.0, seed=0)
    assert (no_shared.mean_shape == 0).all() and (no_shared.translations == 0).all()
    weighted = T.gpa_sequences(2, 3, 4, weights=True, weight_floor=0.2, seed=0)
    assert weighted.weights.shape == (2, 3, 4) and (weighted.weights >= 0.2).all() and (weighted.weights < 1.2).all()
    torch.testing.assert_close(weighted.S, T.gpa_sequences(2, 3, 4, seed=0).S, atol=0, rtol=0)  # weights drawn last
    masked = T.gpa_sequences(4, 50, 10, missing=0.5, seed=0)
    assert set(masked.weights.unique().tolist()) == {0.0, 1.0}
    assert ((masked.weights > 0).sum(-1) >= 3).all()  # at least 3 visible points per frame
    assert 0.3 < (masked.weights == 0).double().mean() < 0.55
    tiny = T.gpa_sequences(2, 20, 4, weights=True, missing=0.9, seed=0)
    assert ((tiny.weights > 0).sum(-1) >= 3).all() and (tiny.weights[tiny.weights > 0] >= 0.1).all()
    with pytest.raises(ValueError, match="missing"):
        T.gpa_sequences(1, 2, 3, missing=1.0)
    seq = T.gpa_sequences(2, 3, 4, dtype=torch.float32, seed=0)
    assert all(t.dtype == torch.float32 for t in (seq.S, seq.mean_shape, seq.rotations, seq.translations))


def test_a_zero_scale_term_does_not_advance_the_generator():
    g1, g2 = T.generator(3), T.generator(3)
    T.gpa_sequences(2, 3, 4, translation=0.0, generator=g1)
    torch.randn(2, 1, 4, 3, dtype=torch.float64, generator=g2)
    torch.randn(2, 3, 4, 3, dtype=torch.float64, generator=g2)
    T.random_rotations((2, 3), generator=g2)
    assert torch.equal(torch.randn(5, generator=g1), torch.randn(5, generator=g2))


# ---------------------------------------------------------------------------------------------
# degenerate families
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(T.MATRIX_FAMILIES))
def test_matrix_family_has_its_stated_singular_values_and_determinant(name):
    family = T.MATRIX_FAMILIES[name]
    M = family()
    assert M.shape == (3, 3) and M.dtype == torch.float64 and family.name == name
    U, s, Vh = torch.linalg.svd(M)
    expected = torch.tensor(family.singular_values, dtype=torch.float64)
    torch.testing.assert_close(s, expected, atol=1e-14 * max(1.0, expected[0].item()), rtol=0)
    assert int((s > 1e-14 * max(1.0, s[0].item())).sum()) == family.rank
    if family.det_sign == 0:
        assert family.rank < 3 and torch.linalg.det(M).abs() < 1e-12
    else:  # det's sign from the factors (reliable even where det itself is ~1e-18)
        assert family.rank == 3 and torch.sign(torch.linalg.det(U @ Vh)).item() == family.det_sign
    assert family(torch.float32).dtype == torch.float32
    assert family.note


@pytest.mark.parametrize("name", sorted(T.POINT_FAMILIES))
def test_point_family_has_its_stated_cross_covariance_rank(name):
    family = T.POINT_FAMILIES[name]
    X, Y, w = family()
    assert X.shape == Y.shape and X.shape[-1] == 3 and X.shape[0] >= 3
    wn = torch.ones(X.shape[0], dtype=torch.float64) if w is None else w
    assert (wn >= 0).all() and wn.sum() > 0
    xm, ym = (wn[:, None] * X).sum(0) / wn.sum(), (wn[:, None] * Y).sum(0) / wn.sum()
    H = ((wn[:, None] * (Y - ym)).mT @ (X - xm))
    s = torch.linalg.svdvals(H)
    assert int((s > 1e-10 * max(1.0, s[0].item())).sum()) == family.rank
    if family.rank == 3:
        assert torch.sign(torch.linalg.det(H)).item() == family.det_sign
    else:
        assert family.det_sign == 0
    assert family(torch.float32).X.dtype == torch.float32
    assert family.note


def test_family_builders_return_fresh_tensors():
    a, b = T.MATRIX_FAMILIES["identity"](), T.MATRIX_FAMILIES["identity"]()
    a.requires_grad_()
    assert not b.requires_grad


# ---------------------------------------------------------------------------------------------
# measures and checks
# ---------------------------------------------------------------------------------------------
def test_measures():
    theta = torch.tensor([0.0, 0.3, 2.0, math.pi], dtype=torch.float64)
    c, s = theta.cos(), theta.sin()
    z, o = torch.zeros_like(theta), torch.ones_like(theta)
    Rz = torch.stack((c, -s, z, s, c, z, z, z, o), -1).reshape(4, 3, 3)
    R = T.random_rotations(4, seed=2)
    torch.testing.assert_close(T.rotation_angle(R, R @ Rz), theta, atol=1e-7, rtol=0)
    X, Y = T.point_pairs(3, 8, noise=0.0, translation=0.0, offset=0.0, seed=4)
    Rt = T.random_rotations(3, seed=5)  # the rotation point_pairs drew (seed + 1)
    zero = T.kabsch_objective(X, Y, Rt, torch.zeros(3, 3), torch.ones(3), torch.ones(3, 8))
    assert zero.abs().max() < 1e-20
    A = torch.randn(2, 4, 5, 3, dtype=torch.float64)
    torch.testing.assert_close(T.nuclear_norm(A), torch.linalg.svdvals(A.reshape(2, 4, 15)).sum())


def test_check_gradients_passes_smooth_functions_and_catches_wrong_ones():
    M = T.well_conditioned(2, dtype=torch.float32).requires_grad_()
    seen = []

    def polar(m):
        seen.append(m.dtype)
        return procrustes.special_procrustes(m)

    assert T.check_gradients(polar, (M,))
    assert set(seen) == {torch.float64}  # float32 inputs are checked in float64

    class WrongBackward(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return 2 * x

        @staticmethod
        def backward(ctx, g):
            return 3 * g

    x = torch.randn(4, dtype=torch.float64, requires_grad=True)
    with pytest.raises(GradcheckError):
        T.check_gradients(WrongBackward.apply, x, gradgrad=False)
    with pytest.raises(ValueError, match="requires grad"):
        T.check_gradients(torch.sin, torch.randn(3, dtype=torch.float64))


def test_central_differences():
    x = torch.randn(3, 4, dtype=torch.float64)
    idx, d = T.central_differences(lambda y: y.pow(3).sum(), x, every=2)
    torch.testing.assert_close(d, 3 * x.reshape(-1)[idx] ** 2, atol=1e-8, rtol=1e-8)
    assert idx.tolist() == list(range(0, 12, 2))


def test_devices():
    found = T.devices()
    assert found[0] == torch.device("cpu")
    assert (torch.device("cuda") in found) == torch.cuda.is_available()


def test_module_imports_no_optional_packages():
    code = ("import sys, procrustes.testing; bad = [m for m in ('scipy', 'hypothesis', 'matplotlib', 'roma') "
            "if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT, timeout=120)


# ---------------------------------------------------------------------------------------------
# benchmarks/harness.py (structure only: nothing here asserts on speed)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def harness():
    sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    try:
        import harness as module
    finally:
        sys.path.remove(str(REPO_ROOT / "benchmarks"))
    return module


def test_time_call_follows_its_policy(harness):
    calls = []

    def fn():
        calls.append(1)

    t = harness.time_call(fn, repeats=3, min_repeat_s=0.0, warmup=2)
    assert t.repeats == len(t.samples_s) == 3 and t.inner_loops == 1 and len(calls) == 2 + 3
    assert all(math.isfinite(s) and s >= 0 for s in t.samples_s) and t.clock == "perf_counter"
    assert set(t.to_dict()) == {"median_s", "samples_s", "inner_loops", "repeats", "spread"}
    assert t.median_s == sorted(t.samples_s)[1] and t.spread >= 1
    calls.clear()
    t = harness.time_call(fn, repeats=5, min_repeat_s=0.0, long_call_repeats=((-1.0, 2),))  # every call is "long"
    assert t.repeats == 2 and len(calls) == 1 + 2
    calls.clear()
    t = harness.time_call(fn, repeats=5, budget_s=-1.0)  # the warm-up is over budget: it is the only sample
    assert t.repeats == 1 and t.samples_s == [t.warmup_s] and len(calls) == 1
    t = harness.time_call(fn, repeats=2, min_repeat_s=1e-3)
    assert t.inner_loops >= 1 and t.repeats == 2


def test_using_threads_restores(harness):
    before = torch.get_num_threads()
    with harness.using_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_environment_record_and_writer(harness, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO_ROOT)  # the command is recorded as typed from the repository root
    run = harness.Run(["benchmarks/x.py", "--quick"], warn_backend=False)
    env = run.environment(torch_threads=1)
    for key in ("command", "cpu", "load_average_1min_at_start", "load_average_1min_at_end", "torch", "numpy",
                "procrustes_backend", "procrustes_extension", "procrustes_extension_rebuilt_during_run", "git_head"):
        assert key in env
    assert env["command"] == "python benchmarks/x.py --quick" and env["torch_threads"] == 1
    lines = harness.environment_lines(env)
    assert lines[:3] == ["## Environment", "", "- command: `python benchmarks/x.py --quick`"]
    assert run.elapsed_s >= 0

    payload = {"environment": env, "rows": [1.5, None]}
    figure = []
    written = harness.write_results("demo", markdown="# demo\n", payload=payload, results_dir=tmp_path / "results",
                                    json_path=tmp_path / "extra.json", figures={"png": figure.append},
                                    log=lambda _: None)
    assert sorted(p.name for p in written) == ["demo.json", "demo.md", "demo.png", "extra.json"]
    assert (tmp_path / "results" / "demo.md").read_text() == "# demo\n"
    assert json.loads((tmp_path / "results" / "demo.json").read_text()) == json.loads(json.dumps(payload, default=str))
    assert figure == [tmp_path / "results" / "demo.png"]
    skipped = harness.write_results("other", markdown="x", payload=payload, results_dir=tmp_path / "results",
                                    json_path=tmp_path / "only.json", no_write=True, log=lambda _: None)
    assert skipped == [tmp_path / "only.json"] and not (tmp_path / "results" / "other.md").exists()


def test_standard_arguments(harness):
    import argparse

    parser = harness.add_standard_arguments(argparse.ArgumentParser(), quick="q", repeats="r", min_repeat_s="m",
                                            threads=1, memory_child=True)
    args = parser.parse_args(["--quick", "--no-write", "--json", "out.json", "--repeats", "2", "--min-repeat-s",
                              "0.01"])
    assert args.quick and args.no_write and args.json == Path("out.json") and args.repeats == 2
    assert args.min_repeat_s == 0.01 and args.threads == 1 and args.memory_child is None


def test_memory_helpers(harness, tmp_path):
    record, result = harness.measure_peak(lambda: torch.ones(1000).sum().item())
    assert result == 1000.0
    assert {"peak_growth_bytes", "rss_before_bytes", "peak_was_reset", "single_call_s"} <= set(record)
    child = tmp_path / "child.py"
    child.write_text("import json, sys\nspec = json.loads(sys.argv[2])\nassert sys.argv[1] == '--memory-child'\n"
                     "if spec.get('fail'):\n    raise SystemExit('child failed')\n"
                     "print('noise')\nprint(json.dumps({'peak_growth_bytes': 7 * spec['n']}))\n")
    assert harness.run_memory_child(child, {"n": 3}) == {"n": 3, "peak_growth_bytes": 21}
    assert harness.run_memory_child(child, {"n": 3, "fail": True})["error"] == "child failed"
