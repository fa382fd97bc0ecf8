"""Backend reporting, the import behaviour when the extension cannot load (missing, ABI
mismatch, corrupt), PROCRUSTES_REQUIRE_EXT, and the pure-PyTorch fallback."""
import os
import shutil
import subprocess
import sys
import textwrap

import pytest
import torch

import procrustes
from procrustes import _library

PACKAGE = os.path.dirname(procrustes.__file__)


def _package_copy(tmp_path, extension_bytes=None):
    """A copy of the procrustes package under tmp_path/site, with `extension_bytes` as its
    compiled extension (None: no extension at all)."""
    site = tmp_path / "site"
    shutil.copytree(PACKAGE, site / "procrustes", ignore=shutil.ignore_patterns("_C*.so", "__pycache__"))
    if extension_bytes is not None:
        (site / "procrustes" / "_C.abi3.so").write_bytes(extension_bytes)
    return site


def _run(site, code, require=False):
    env = {k: v for k, v in os.environ.items() if k != _library.REQUIRE_ENV}
    if require:
        env[_library.REQUIRE_ENV] = "1"
    env["PYTHONPATH"] = str(site)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          cwd=str(site), timeout=300)


IMPORT_AND_REPORT = """
import warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import procrustes
print("backend", procrustes.backend())
print("warnings", len(caught))
for w in caught:
    print("warning", w.category.__name__, w.message)
"""


def test_backend_is_reported():
    assert procrustes.backend() in ("cpp", "reference")
    if procrustes.backend() == "cpp":
        assert procrustes.extension_error() is None
    with pytest.raises(ValueError, match="device must be"):
        procrustes.backend("mps")


def test_every_op_has_a_kernel_for_every_key():
    sources = _library.kernel_sources()
    for name in _library.SCHEMAS:
        for key in _library.DISPATCH_KEYS:
            assert sources[(name, key)] in ("cpp", "reference")
            assert torch._C._dispatch_has_kernel_for_dispatch_key(f"procrustes::{name}", key), (name, key)


def test_a_loaded_extension_serves_every_op_on_the_cpu():
    """With the extension loaded, no op may fall back to its reference kernel on the CPU: a stale
    build missing one op's kernels would otherwise only make that op's compiled-kernel tests skip."""
    if procrustes.backend() != "cpp":
        pytest.skip("the extension is not loaded (PROCRUSTES_REQUIRE_EXT=1 makes that an error in CI)")
    sources = _library.kernel_sources()
    assert [name for name in _library.SCHEMAS if sources[(name, "CPU")] != "cpp"] == []


def test_missing_extension_warns_once_with_the_reason_and_falls_back(tmp_path):
    result = _run(_package_copy(tmp_path), IMPORT_AND_REPORT)
    assert result.returncode == 0, result.stderr
    assert "backend reference" in result.stdout
    assert "warnings 1" in result.stdout
    assert "ExtensionWarning" in result.stdout and "missing: there is no compiled procrustes._C" in result.stdout
    assert "circular import" not in result.stdout + result.stderr


@pytest.mark.skipif(procrustes.backend() != "cpp", reason="needs the built extension to truncate")
@pytest.mark.parametrize("keep", [0.1, 0.5, 0.9])
def test_truncated_extension_warns_instead_of_crashing(tmp_path, keep):
    built = next(p for p in os.listdir(PACKAGE) if p.startswith("_C") and p.endswith(".so"))
    data = open(os.path.join(PACKAGE, built), "rb").read()
    result = _run(_package_copy(tmp_path, data[: int(len(data) * keep)]), IMPORT_AND_REPORT)
    assert result.returncode == 0, f"exit {result.returncode}: {result.stderr}"
    assert "backend reference" in result.stdout
    assert "corrupt:" in result.stdout and "truncated" in result.stdout


def test_garbage_extension_warns(tmp_path):
    result = _run(_package_copy(tmp_path, b"this is not a shared library" * 100), IMPORT_AND_REPORT)
    assert result.returncode == 0, result.stderr
    assert "corrupt:" in result.stdout and "not an ELF shared library" in result.stdout


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler to build a mismatched library")
def test_abi_mismatch_is_named(tmp_path):
    """A library that needs a symbol the installed torch lacks, as a build for another torch does."""
    source = tmp_path / "mismatch.c"
    source.write_text("extern void aoti_torch_symbol_from_a_future_torch(void);\n"
                      "void *PyInit__C(void) { aoti_torch_symbol_from_a_future_torch(); return 0; }\n")
    library = tmp_path / "mismatch.so"
    subprocess.run(["cc", "-shared", "-fPIC", str(source), "-o", str(library)], check=True)
    result = _run(_package_copy(tmp_path, library.read_bytes()), IMPORT_AND_REPORT)
    assert result.returncode == 0, result.stderr
    assert "ABI mismatch" in result.stdout and "aoti_torch_symbol_from_a_future_torch" in result.stdout


def test_require_ext_makes_a_missing_extension_an_error(tmp_path):
    result = _run(_package_copy(tmp_path), "import procrustes", require=True)
    assert result.returncode != 0
    assert "PROCRUSTES_REQUIRE_EXT=1 but the C++ extension procrustes._C could not be loaded: missing" in result.stderr


def test_fallback_backend_works_end_to_end(tmp_path):
    """Without the extension the same API runs on the reference kernels, gradients included."""
    result = _run(
        _package_copy(tmp_path),
        """
        import warnings
        warnings.simplefilter("ignore")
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
        try:
            procrustes.kabsch(X, Y, -w)
        except ValueError as exc:
            assert "non-negative" in str(exc)
        else:
            raise AssertionError("negative weights accepted")
        print("fallback ok")
        """,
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
        _package_copy(tmp_path),
        f"""
        import warnings
        warnings.simplefilter("ignore")
        import torch, procrustes
        assert procrustes.backend() == "reference"
        X, Y = torch.load({str(inputs)!r})
        torch.save(tuple(procrustes.kabsch(X, Y, scale=True)), {str(outputs)!r})
        """,
    )
    assert result.returncode == 0, result.stderr
    fallback = torch.load(outputs)
    for a, b in zip(procrustes.kabsch(X, Y, scale=True), fallback):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
