"""The compiled extension is ABI-stable: it imports nothing of libtorch's C++ API, exports only
its module init, and is tagged for the limited Python API (docs/ops.md). The two-torch run of
one wheel is scripts/check_packaging.sh."""
import glob
import os
import shutil
import subprocess

import pytest

import procrustes

PACKAGE = os.path.dirname(procrustes.__file__)
LIBRARIES = glob.glob(os.path.join(PACKAGE, "_C*.so"))

pytestmark = [
    pytest.mark.skipif(procrustes.backend() != "cpp" or not LIBRARIES, reason="needs the built extension"),
    pytest.mark.skipif(shutil.which("nm") is None, reason="needs binutils' nm"),
]


def _symbols(*flags):
    out = subprocess.run(["nm", "-D", "-C", *flags, LIBRARIES[0]], capture_output=True, text=True, check=True).stdout
    return [line.split()[-1] if line.split() else "" for line in out.splitlines()]


def test_no_libtorch_cpp_symbol_is_imported():
    imported = [s for s in _symbols("--undefined-only") if s.startswith(("at::", "c10::", "torch::"))]
    assert not imported, imported


def test_only_the_module_init_is_exported_from_the_project():
    defined = _symbols("--defined-only")
    assert "PyInit__C" in defined
    assert not [s for s in defined if "procrustes" in s or s.startswith(("at::", "c10::", "torch::"))]


def test_the_library_is_built_for_the_limited_api():
    assert os.path.basename(LIBRARIES[0]) == "_C.abi3.so"
