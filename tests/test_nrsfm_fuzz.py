"""Every corrupt sequence file is a DataError naming the file, never a raw exception: seeded
truncations, byte flips and structural edits of a valid file of every format."""
import json

import numpy as np
import pytest
from scipy.io import savemat

from nrsfm_models.data import Sequence
from nrsfm_models.data.sequence import DataError
from nrsfm_models.data.tracks import load_sequence, save_tracks_csv

BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0 5 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT Head
    {
      OFFSET 0 5 1
      CHANNELS 3 Zrotation Yrotation Xrotation
      End Site
      {
        OFFSET 0 2 0
      }
    }
  }
  JOINT Leg
  {
    OFFSET 2 -5 0
    CHANNELS 3 Zrotation Yrotation Xrotation
  }
}
MOTION
Frames: 8
Frame Time: 0.0083
"""


def _valid(tmp_path, fmt: str):
    rng = np.random.default_rng(0)
    F, P = 8, 5
    W, S = rng.normal(size=(F, P, 2)), rng.normal(size=(F, P, 3))
    path = tmp_path / f"valid.{fmt}"
    if fmt == "npz":
        np.savez(path, W=W, S=S, mask=np.ones((F, P), bool))
    elif fmt == "csv":
        save_tracks_csv(path, W, np.ones((F, P), bool))
    elif fmt == "json":
        path.write_text(json.dumps([{"kp_loc": W[f].T.tolist(), "kp_vis": [1] * P, "kp_loc_3d": S[f].T.tolist()}
                                    for f in range(F)]))
    elif fmt == "mat":
        savemat(path, {"W": W.transpose(0, 2, 1).reshape(2 * F, P), "S": S.transpose(0, 2, 1).reshape(3 * F, P),
                       "Rs": np.tile(np.eye(3)[:2], (F, 1)), "list": np.array([[1, 2], [2, 3]])})
    else:
        motion = "\n".join(" ".join(f"{v:.3f}" for v in rng.normal(size=15) * 10) for _ in range(F))
        path.write_text(BVH + motion + "\n")
    return path


def _corruptions(data: bytes, fmt: str, rng):
    """(what, bytes) pairs: truncations, byte flips, and text edits where the format is text."""
    n = len(data)
    for cut in sorted({0, 1, 10, n // 4, n // 2, (3 * n) // 4, n - 3}):
        yield f"truncated to {cut}", data[:cut]
    for k in range(12):
        b = bytearray(data)
        for i in rng.choice(n, size=1 + k % 4, replace=False):
            b[i] = int(rng.integers(256))
        yield f"bytes flipped #{k}", bytes(b)
    yield "not utf-8", b"\xff\xfe\x00garbage\x80"
    if fmt in ("csv", "json", "bvh"):
        text = data.decode()
        edits = {
            "csv": [("frame,point", "frame,pt"), ("\n1,", "\n-1,"), ("\n2,3,", "\nx,3,"), ("\n3,", "\n3.5,"),
                    (",", ";")],
            "json": [('"kp_loc"', '"kp_lox"'), ("[[", "[["), ('"kp_vis": [1', '"kp_vis": ["a"'), ("[{", "[3, {"),
                     ("[1, 1, 1, 1, 1]", "[1, 1]")],
            "bvh": [("Zrotation", "Qrotation"), ("Frames: 8", "Frames: 9"), ("Frames: 8", "Frames: x"),
                    ("OFFSET 0 5 0", "OFFSET 0 5"), ("}\n}\nMOTION", "}\nMOTION"), ("CHANNELS 3", "CHANNELS 4"),
                    ("Frame Time: 0.0083", "Frame Time: fast"), ("MOTION", "MOTON")],
        }[fmt]
        for old, new in edits:
            yield f"{old!r} -> {new!r}", text.replace(old, new, 1).encode()


@pytest.mark.parametrize("fmt", ["npz", "csv", "json", "mat", "bvh"])
def test_corrupt_files_are_data_errors_naming_the_file(tmp_path, fmt):
    valid = _valid(tmp_path, fmt)
    assert isinstance(load_sequence(valid), Sequence)
    rng = np.random.default_rng(1)
    outcomes = {"DataError": 0, "loaded": 0}
    for what, data in _corruptions(valid.read_bytes(), fmt, rng):
        path = tmp_path / f"corrupt.{fmt}"
        path.write_bytes(data)
        try:
            seq = load_sequence(path)
        except DataError as exc:
            assert str(path) in str(exc), (what, exc)
            assert "\n" not in str(exc).strip(), (what, exc)
            outcomes["DataError"] += 1
        except Exception as exc:  # noqa: BLE001 - the point of the test
            pytest.fail(f"{fmt} {what}: {type(exc).__name__}: {exc}")
        else:  # a flip in a number can still be a valid file: then it must be a sane sequence
            assert isinstance(seq, Sequence) and np.isfinite(seq.W).all(), what
            outcomes["loaded"] += 1
    assert outcomes["DataError"] >= 8, outcomes  # the corruptions do reach the error paths


def test_a_bvh_rotation_about_an_unknown_axis_is_an_error(tmp_path):
    path = _valid(tmp_path, "bvh")
    path.write_text(path.read_text().replace("Xrotation", "Wrotation", 1))
    with pytest.raises(DataError, match="bad CHANNELS"):
        load_sequence(path)
