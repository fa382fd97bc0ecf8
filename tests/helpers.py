"""The tests' builders and measures live in the library, in ``procrustes.testing``; this module
re-exports them for the test files that import ``helpers``."""
from procrustes.testing import (  # noqa: F401
    MATRIX_FAMILIES,
    POINT_FAMILIES,
    check_gradients,
    devices,
    generator,
    gpa_sequences,
    kabsch_objective,
    orthonormality_error,
    point_pairs,
    random_rotations,
    rotation_angle,
    well_conditioned,
)
