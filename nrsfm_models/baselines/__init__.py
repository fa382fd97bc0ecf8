"""Classical NRSfM baselines, run on the same tracks and scored by the same metrics as the deep
model: ``bmm`` is Dai, Li and He's block matrix method (CVPR 2012)."""
from .bmm import BMMNotConverged, BMMResult, bmm, default_rank, shapes_from_rotations

__all__ = ["BMMNotConverged", "BMMResult", "bmm", "default_rank", "shapes_from_rotations"]
