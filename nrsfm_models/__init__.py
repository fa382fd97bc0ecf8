"""The AAAI-2025 deep NRSfM pipeline ("Deep Non-rigid Structure-from-Motion Revisited:
Canonicalization and Sequence Modeling", Deng et al.) built on `procrustes`.

``data`` (loaders, cameras, windows), ``models`` (predictor, context layer, network),
``losses``, ``metrics``, ``config``, ``training``, ``evaluation``, ``experiments`` and ``cli``
(the ``nrsfm`` command) each live in their own module; docs/nrsfm.md describes them.
"""
