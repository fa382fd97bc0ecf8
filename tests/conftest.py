import os
import sys

import pytest
import torch
from hypothesis import HealthCheck, settings

sys.path.insert(0, os.path.dirname(__file__))

import procrustes  # noqa: E402

settings.register_profile(
    "ci", deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


def pytest_report_header(config):
    return f"procrustes backend: {procrustes.backend()} (torch {torch.__version__})"


@pytest.fixture(autouse=True, scope="session")
def _require_extension():
    # Under PROCRUSTES_REQUIRE_EXT=1 the import itself already fails without the extension;
    # this keeps the suite from ever passing on the fallback when CI asked for the C++ build.
    if os.environ.get("PROCRUSTES_REQUIRE_EXT") == "1":
        assert procrustes.backend() == "cpp", procrustes.extension_error()


@pytest.fixture(autouse=True)
def _run_in_an_empty_folder(tmp_path_factory, monkeypatch):
    # No test may depend on the folder pytest was started from: a user's runs/ (left by
    # `make demo`) or stray files there must never change an outcome.
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))
