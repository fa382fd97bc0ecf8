"""Backend reporting, schema mirroring, the pure-PyTorch fallback and PROCRUSTES_REQUIRE_EXT."""
import os
import subprocess
import sys
import textwrap

import pytest
import torch

import procrustes
from procrustes import _schemas

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Makes `import procrustes._C` fail in a child interpreter, as on a machine without the build.
BLOCK_EXTENSION = textwrap.dedent(
    """
    import importlib.abc, sys
    class _Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name == "procrustes._C":
                raise ImportError("extension blocked for this test")
    sys.meta_path.insert(0, _Block())
    """
)


def _run(code, env_extra=None):
    env = {k: v for k, v in os.environ.items() if k != "PROCRUSTES_REQUIRE_EXT"}
    env.update(env_extra or {})
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", BLOCK_EXTENSION + textwrap.dedent(code)],
                          capture_output=True, text=True, env=env, cwd=REPO, timeout=300)


def test_backend_is_reported():
    assert procrustes.backend() in ("cpp", "reference")
    if procrustes.backend() == "cpp":
        assert procrustes.extension_error() is None


@pytest.mark.skipif(procrustes.backend() != "cpp", reason="compares the C++ registrations")
@pytest.mark.parametrize("name", sorted(_schemas.SCHEMAS))
def test_cpp_schemas_match_python_mirror(name):
    registered = str(getattr(torch.ops.procrustes, name).default._schema)
    mirrored = str(torch._C.parse_schema(f"{_schemas.NAMESPACE}::{_schemas.SCHEMAS[name]}"))
    assert registered == mirrored


def test_require_ext_makes_a_missing_extension_an_error():
    result = _run("import procrustes", {"PROCRUSTES_REQUIRE_EXT": "1"})
    assert result.returncode != 0
    assert "PROCRUSTES_REQUIRE_EXT=1 but the C++ extension procrustes._C could not be loaded" in result.stderr


def test_fallback_backend_works_end_to_end():
    """Without the extension the same API runs on the reference kernels, gradients included."""
    result = _run(
        """
        import torch, procrustes
        from torch.autograd import gradcheck, gradgradcheck
        assert procrustes.backend() == "reference", procrustes.backend()
        g = torch.Generator().manual_seed(0)
        X = torch.randn(2, 6, 3, dtype=torch.float64, generator=g, requires_grad=True)
        Y = torch.randn(2, 6, 3, dtype=torch.float64, generator=g, requires_grad=True)
        w = (torch.rand(2, 6, dtype=torch.float64, generator=g) + 0.5).requires_grad_()
        fn = lambda x, y, w: tuple(procrustes.kabsch(x, y, w, scale=True))
        assert gradcheck(fn, (X, Y, w), fast_mode=True)
        assert gradgradcheck(fn, (X, Y, w), fast_mode=True)
        M = torch.randn(4, 3, 3, dtype=torch.float64, generator=g, requires_grad=True)
        assert gradcheck(procrustes.special_procrustes, (M,), fast_mode=True)
        R = procrustes.special_procrustes(torch.zeros(3, 3))
        assert torch.equal(R, torch.eye(3)), R
        S = torch.randn(2, 4, 6, 3, dtype=torch.float64, generator=g, requires_grad=True)
        for mode in procrustes.gpa_modes.MODES:
            out = procrustes.gpa(S, backward=mode)
            assert out.converged.all()
            (grad,) = torch.autograd.grad(out.aligned.square().sum(), S)
            assert torch.isfinite(grad).all()
        print("fallback ok")
        """
    )
    assert result.returncode == 0, result.stderr
    assert "fallback ok" in result.stdout


@pytest.mark.skipif(procrustes.backend() != "cpp", reason="compares the two backends")
def test_fallback_and_cpp_agree(tmp_path):
    g = torch.Generator().manual_seed(3)
    X = torch.randn(5, 8, 3, dtype=torch.float64, generator=g)
    Y = torch.randn(5, 8, 3, dtype=torch.float64, generator=g)
    inputs, outputs = tmp_path / "inputs.pt", tmp_path / "outputs.pt"
    torch.save((X, Y), inputs)
    result = _run(
        f"""
        import torch, procrustes
        assert procrustes.backend() == "reference"
        X, Y = torch.load({str(inputs)!r})
        torch.save(tuple(procrustes.kabsch(X, Y, scale=True)), {str(outputs)!r})
        """
    )
    assert result.returncode == 0, result.stderr
    fallback = torch.load(outputs)
    for a, b in zip(procrustes.kabsch(X, Y, scale=True), fallback):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
