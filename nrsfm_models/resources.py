"""The training configurations (``configs/``) and real sequences (``bundled/``) that ship inside
the package. They are found through ``importlib.resources``, never from the working directory
or a repository root, so that ``nrsfm`` works from any install and any folder.

A sequence reference is resolved in this order:

1. a file that exists: the user's own file always wins;
2. a bundled path, relative to ``bundled/``: ``npz/akhter_drink.npz``, ``akhter2008/drink.mat``,
   ``cmu_mocap_bvh/scaled_131_01.bvh``;
3. a short name, the stem of a normalised copy in ``bundled/npz/``: ``akhter_drink``;
4. a path from before these files moved into the package, ``data/<bundled path>`` (the
   ``config.json`` of older run folders), mapped silently onto the bundled file.

A configuration reference is a file, or a bundled name with or without ``.json`` (``akhter``),
or the old ``configs/<name>.json``.
"""
from __future__ import annotations

import atexit
import contextlib
from importlib.resources import as_file, files
from pathlib import Path

from .data.sequence import DataError

# The folders of bundled/ whose files load_sequence reads. perspective_sparse/ holds ToTem's raw
# .mat layout, which no loader reads; its npz/ copies are the loadable form.
SEQUENCE_FOLDERS = ("npz", "akhter2008", "cmu_mocap_bvh")
SHORT_NAME_FOLDER = "npz"
LEGACY_DATA_PREFIX, LEGACY_CONFIG_PREFIX = "data/", "configs/"

# From a zip import a resource is no file; as_file extracts a copy, kept until the process exits.
_extracted = contextlib.ExitStack()
atexit.register(_extracted.close)


class PackageDataMissing(FileNotFoundError):
    """The package was built without its configs/ or bundled/ files (package-data globs)."""


def _folder(name: str):
    folder = files("nrsfm_models") / name
    if not folder.is_dir():
        raise PackageDataMissing(f"nrsfm_models was installed without its package data (no {name}/ beside "
                                f"{files('nrsfm_models')}); reinstall from a build that includes it")
    return folder


def _relative_files(folder, prefix: str = ""):
    for child in sorted(folder.iterdir(), key=lambda c: c.name):
        if child.name == "__pycache__":
            continue
        if child.is_dir():
            yield from _relative_files(child, f"{prefix}{child.name}/")
        else:
            yield prefix + child.name


def _real_path(resource) -> Path:
    return resource if isinstance(resource, Path) else _extracted.enter_context(as_file(resource))


def list_configs() -> list:
    """The bundled configuration names, e.g. ``["akhter", "c3dpo", ...]``."""
    return [name[:-len(".json")] for name in _relative_files(_folder("configs")) if name.endswith(".json")]


def list_bundled() -> list:
    """Every bundled file as its path relative to ``bundled/`` (data, intrinsics and README.md)."""
    return list(_relative_files(_folder("bundled")))


def list_sequences() -> list:
    """The bundled sequence names load_sequence accepts: the short names first, then the bundled
    paths of the files that have no short name."""
    loadable = [p for p in list_bundled() if p.split("/")[0] in SEQUENCE_FOLDERS]
    short = [Path(p).stem for p in loadable if p.startswith(SHORT_NAME_FOLDER + "/")]
    return short + [p for p in loadable if not p.startswith(SHORT_NAME_FOLDER + "/")]


def bundled_path(relative: str) -> Path:
    """The file at ``relative`` inside ``bundled/``, e.g. ``bundled_path("npz/akhter_drink.npz")``."""
    if relative not in list_bundled():
        raise FileNotFoundError(f"no bundled file {relative!r}; bundled: {', '.join(list_bundled())}")
    return _real_path(_folder("bundled").joinpath(*relative.split("/")))


def config_path(reference) -> Path:
    """A configuration file: ``reference`` itself when it is a file, else the bundled config of
    that name (``akhter``, ``akhter.json`` or the old ``configs/akhter.json``)."""
    path = Path(reference).expanduser()
    if path.is_file():
        return path
    name = path.as_posix().removeprefix(LEGACY_CONFIG_PREFIX).removesuffix(".json")
    if name in list_configs():
        return _real_path(_folder("configs") / f"{name}.json")
    raise FileNotFoundError(f"config {str(reference)!r} does not exist: no such file and no bundled config of that "
                            f"name; bundled configs: {', '.join(list_configs())}")


def sequence_path(reference) -> Path:
    """A sequence file: ``reference`` itself when it is a file, else the bundled sequence it names
    (the order is in this module's docstring)."""
    path = Path(reference).expanduser()
    if path.is_file():
        return path
    name = path.as_posix().removeprefix(LEGACY_DATA_PREFIX)
    bundled = list_bundled()
    for candidate in (name, f"{SHORT_NAME_FOLDER}/{name}.npz"):
        if candidate in bundled:
            return bundled_path(candidate)
    raise DataError(f"sequence {str(reference)!r}: no such file and no bundled sequence of that name; bundled "
                    f"sequences: {', '.join(list_sequences())} (short names stand for {SHORT_NAME_FOLDER}/<name>.npz)")
