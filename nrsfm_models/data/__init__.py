"""Loaders for NRSfM sequences, synthetic cameras and windowing into training samples."""
from .akhter import load_akhter_mat
from .bvh import BvhSkeleton, load_bvh
from .c3dpo_json import load_c3dpo_json
from .cameras import orthographic_cameras
from .mocap import mocap_sequence
from .npz import load_npz, save_npz, save_npz_if_changed
from .sequence import Sequence
from .windows import Windows, concat_windows, fitting_dilation, make_windows, windows_at

__all__ = [
    "BvhSkeleton", "Sequence", "Windows", "concat_windows", "fitting_dilation", "load_akhter_mat", "load_bvh", "load_c3dpo_json", "load_npz",
    "make_windows", "mocap_sequence", "orthographic_cameras", "save_npz", "save_npz_if_changed", "windows_at",
]
