"""nrsfm_models.resources: the bundled configs and sequences resolve from any working directory
(as from a non-editable install), by name or by path, with clear errors for unknown names."""
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from nrsfm_models import resources
from nrsfm_models.cli import main
from nrsfm_models.config import load_config
from nrsfm_models.data import Sequence, save_npz
from nrsfm_models.data.sequence import DataError
from nrsfm_models.training import TrainConfig, load_run, load_sequence, train

REPO = Path(__file__).resolve().parents[1]  # only to put the package on the subprocesses' PYTHONPATH
TINY = dict(steps=2, batch=4, width=32, log_every=100, plots=False)


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """A working directory outside the repository, where no relative path reaches its files."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_bundled_files_resolve_from_outside_the_repository(elsewhere):
    assert resources.list_configs() == ["akhter", "c3dpo", "ddp_cpu_2proc", "paper"]
    bundled = resources.list_bundled()
    assert "README.md" in bundled and "npz/akhter_drink.npz" in bundled
    assert {Path(p).suffix for p in bundled} == {".md", ".mat", ".npz", ".bvh", ".txt"}
    package = Path(resources.__file__).parent
    for relative in bundled:
        path = resources.bundled_path(relative)
        assert path.is_absolute() and path.is_file() and package in path.parents
    for name in resources.list_configs():
        assert resources.config_path(name).is_file()
    for name in resources.list_sequences():
        assert resources.sequence_path(name).is_file()
    assert load_sequence("akhter_yoga").n_frames == 307
    with pytest.raises(FileNotFoundError, match="no bundled file 'npz/missing.npz'; bundled: README.md"):
        resources.bundled_path("npz/missing.npz")


def test_named_configs_and_their_errors(elsewhere):
    shipped = resources.config_path("akhter")
    assert resources.config_path("akhter.json") == resources.config_path("configs/akhter.json") == shipped
    assert load_config("paper").beta == 0.1
    (elsewhere / "akhter.json").write_text(json.dumps({"steps": 7}))
    assert load_config("akhter.json").steps == 7  # the user's own file wins over the bundled name
    assert load_config("akhter").steps == 3000
    with pytest.raises(FileNotFoundError, match=r"config 'akter' does not exist.*bundled configs: akhter, c3dpo, "
                                                r"ddp_cpu_2proc, paper"):
        load_config("akter")


def test_named_sequences_and_their_errors(elsewhere):
    drink = resources.bundled_path("npz/akhter_drink.npz")
    for name in ("akhter_drink", "npz/akhter_drink.npz", "data/npz/akhter_drink.npz"):
        assert resources.sequence_path(name) == drink
    assert resources.sequence_path("data/cmu_mocap_bvh/scaled_131_01.bvh").name == "scaled_131_01.bvh"
    (elsewhere / "npz").mkdir()
    save_npz(Sequence("mine", np.zeros((40, 3, 2)), np.ones((40, 3), bool)), elsewhere / "npz" / "akhter_drink.npz")
    assert resources.sequence_path("npz/akhter_drink.npz") == Path("npz/akhter_drink.npz")  # a real file wins
    assert load_sequence("npz/akhter_drink.npz").n_points == 3
    with pytest.raises(DataError, match=r"sequence 'akhter_drnk': no such file and no bundled sequence.*akhter_dance, "
                                        r"akhter_drink.*cmu_mocap_bvh/scaled_131_01.bvh"):
        load_sequence("akhter_drnk")
    assert "perspective_sparse/data_hulk.mat" not in resources.list_sequences()  # raw ToTem layout, no loader


def assert_user_error(capsys, argv, pattern):
    """A user's mistake: one line on stderr matching ``pattern``, exit status 2, no traceback."""
    import re

    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and re.search(pattern, err) and len(err.strip().splitlines()) == 1, err


def test_cli_names_what_is_missing_without_a_traceback(elsewhere, capsys):
    assert_user_error(capsys, ["train", "--config", "nope", "--quiet"], "bundled configs: akhter, c3dpo")
    assert_user_error(capsys, ["train", "--set", "sequence=nope", "--set", "steps=1", "--quiet"], "bundled sequences: akhter_dance")
    assert not (elsewhere / "runs").exists()  # nothing written before the sequence resolved


def test_an_old_run_folder_with_data_paths_still_evaluates(elsewhere, capsys):
    """Run folders written before the data moved name it as data/npz/...: mapped onto the bundled
    copy, silently."""
    train(TrainConfig(sequence="akhter_yoga", out_dir="run", **TINY), progress=False)
    config = json.loads(Path("run/config.json").read_text())
    assert config["sequence"] == "akhter_yoga"
    Path("run/config.json").write_text(json.dumps({**config, "sequence": "data/npz/akhter_yoga.npz"}))
    assert load_run("run")[0].sequence == "data/npz/akhter_yoga.npz"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        main(["eval", "run", "--no-plots"])
    assert "akhter_yoga" in json.loads(Path("run/eval_metrics.json").read_text())["per_sequence"]
    assert_user_error(capsys, ["eval", "run", "--no-plots", "--sequence", "nope"], "sequence 'nope'")


def _nrsfm(*args, cwd):
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, "-m", "nrsfm_models", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_the_command_trains_a_bundled_config_from_another_folder(tmp_path):
    sets = [a for key, value in TINY.items() for a in ("--set", f"{key}={json.dumps(value)}")]
    done = _nrsfm("train", "--config", "akhter", *sets, "--set", "out_dir=run", "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["sequence"] == "akhter_drink"
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["steps"] == 2
    missing = _nrsfm("train", "--config", "nope", cwd=tmp_path)
    assert missing.returncode == 2 and "bundled configs: akhter" in missing.stderr
    assert "Traceback" not in missing.stderr


def test_a_zipped_install_extracts_real_files(tmp_path, monkeypatch):
    """From a zip import, resources are no files: they come back as extracted copies that the
    loaders (np.load, scipy) can open."""
    import zipfile

    archive = tmp_path / "site.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.write(resources.config_path("akhter"), "nrsfm_models/configs/akhter.json")
        z.write(resources.bundled_path("npz/akhter_yoga.npz"), "nrsfm_models/bundled/npz/akhter_yoga.npz")
    zipped = zipfile.ZipFile(archive)
    monkeypatch.setattr(resources, "files", lambda package: zipfile.Path(zipped, f"{package}/"))
    assert resources.list_configs() == ["akhter"] and resources.list_sequences() == ["akhter_yoga"]
    assert load_config("akhter").steps == 3000
    assert load_sequence("akhter_yoga").n_frames == 307


def test_an_install_without_package_data_says_so(tmp_path, monkeypatch, capsys):
    # From an empty folder: a runs/demo left by `make demo` must not answer first.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(resources, "files", lambda package: tmp_path / "package")
    with pytest.raises(resources.PackageDataMissing, match="installed without its package data"):
        resources.list_configs()
    for argv in (["train", "--config", "akhter"], ["train", "--set", "sequence=akhter_drink", "--quiet"]):
        assert_user_error(capsys, argv, "installed without its package data")
