"""Which point of one sequence is which point of another: marker orders of one skeleton.

A model trained on some sequences reconstructs another without retraining only if their
points are the same body landmarks in the same order (the paper's "unseen" setting). The
Akhter files do not say which marker is which, and four of them have 41 points in two orders:
pickup and yoga in one, stretch in another (drink has 41 points too, but no order of them
matches the others consistently; docs/results.md, "The unseen setting").

The order is found from the 3-D data alone, as a file's marker labels would give it: the
mean inter-point distance matrix of a sequence is nearly the same for any of the skeleton's
poses, so the permutation that best matches two such matrices (a quadratic assignment,
scipy's FAQ from random starts, then pairwise swaps while they help) pairs the markers.
It is found once, checked by a test, and kept in ``MARKER_ORDERS``.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .sequence import DataError, Sequence

# sequence name: the order of its points that puts them in pickup's (and yoga's) order, i.e.
# point i of pickup is point ORDER[i] of this sequence (marker_permutation against the mean of
# pickup's and yoga's distance matrices: correlation 0.955, the best of 200 starts, found by
# half of them; tests/test_nrsfm_correspondence.py)
MARKER_ORDERS = {"akhter_stretch": (23, 24, 25, 26, 20, 21, 18, 19, 22, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38,
                                    39, 40, 0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 9, 11, 12, 13, 14, 15, 17, 16)}
SAME_LAYOUT_CORRELATION = 0.9  # below it two sequences are not treated as one skeleton


def distance_profile(S) -> np.ndarray:
    """(P, P) mean over frames of the inter-point distances of (F, P, 3) shapes, scaled to mean 1."""
    S = np.asarray(S, dtype=np.float64)
    if S.ndim != 3 or S.shape[-1] != 3:
        raise DataError(f"distance_profile: S must have shape (F, P, 3); got {S.shape}")
    if S.shape[0] < 1 or S.shape[1] < 2:
        raise DataError(f"distance_profile: S needs at least one frame and two points; got {S.shape}")
    if not np.isfinite(S).all():
        # a missing 3-D point has no distances: the layout of a partly seen skeleton is undefined
        raise DataError("distance_profile: S has non-finite values (missing points); give complete 3-D shapes")
    d = np.linalg.norm(S[:, :, None] - S[:, None, :], axis=-1).mean(0)
    return d / d.mean()


def layout_correlation(a, b, order=None) -> float:
    """How alike the point layouts of two 3-D sequences (F, P, 3) are: the correlation of their
    distance profiles, with ``b``'s points taken in ``order`` (default: as they are). Near 1 for
    the same landmarks in the same order (the poses may differ); low for another order; 0
    where the point counts differ."""
    A, B = _profile(a), _profile(b)
    if A.shape != B.shape:
        return 0.0
    if order is not None:
        B = B[np.ix_(order, order)]
    return float(np.corrcoef(A.ravel(), B.ravel())[0, 1])


def _profile(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x if x.ndim == 2 else distance_profile(x)


def marker_permutation(reference, other, starts: int = 50, seed: int = 0) -> tuple:
    """(order, correlation): the order of ``other``'s points that best matches ``reference``'s
    layout (each an (F, P, 3) sequence or a (P, P) distance profile), so that
    ``other[:, order]`` is in ``reference``'s order; ``correlation`` is
    layout_correlation(reference, other, order). Deterministic for a given ``seed``."""
    from scipy.optimize import quadratic_assignment

    A, B = _profile(reference), _profile(other)
    if A.shape != B.shape:
        raise DataError(f"marker_permutation: the sequences have {A.shape[0]} and {B.shape[0]} points")
    rng = np.random.default_rng(seed)
    best, best_score = None, -np.inf
    for _ in range(starts):
        order = quadratic_assignment(A, B, method="faq", options={"maximize": True, "rng": rng,
                                                                  "P0": "randomized"}).col_ind
        order, score = _swap_while_better(A, B, order)
        if score > best_score + 1e-12:
            best, best_score = order, score
    return tuple(int(i) for i in best), float(best_score)


def _swap_while_better(A, B, order):
    """Pairwise swaps of ``order`` while one raises the correlation (FAQ stops at a relaxed
    optimum; a few markers close together are often left crossed)."""
    def score(o):
        return float(np.corrcoef(A.ravel(), B[np.ix_(o, o)].ravel())[0, 1])

    order, current = np.array(order), score(order)
    improved = True
    while improved:
        improved = False
        for i in range(len(order)):
            for j in range(i + 1, len(order)):
                order[[i, j]] = order[[j, i]]
                trial = score(order)
                if trial > current + 1e-12:
                    current, improved = trial, True
                else:
                    order[[i, j]] = order[[j, i]]
    return order, current


def reordered(sequence: Sequence, order, name: str = None) -> Sequence:
    """``sequence`` with its points taken in ``order`` (W, mask, S and every per-point extra)."""
    order = np.asarray(order)
    P = sequence.n_points
    if sorted(order.tolist()) != list(range(P)):
        raise DataError(f"reordered: order must be a permutation of the {P} points of {sequence.name}")
    extras = {k: (v[:, order] if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == sequence.W.shape[:2]
                  else v) for k, v in sequence.extras.items()}
    if "edges" in extras:  # bone pairs name points by index: point j is now where order puts it
        position = np.argsort(order)
        extras["edges"] = [tuple(map(int, e)) for e in position[np.asarray(extras["edges"]).reshape(-1, 2)]]
    return replace(sequence, name=name or sequence.name, W=sequence.W[:, order], mask=sequence.mask[:, order],
                   S=None if sequence.S is None else sequence.S[:, order], extras=extras)
