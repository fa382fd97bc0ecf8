"""The AAAI-2025 deep NRSfM pipeline ("Deep Non-rigid Structure-from-Motion Revisited:
Canonicalization and Sequence Modeling", Deng et al.) built on `procrustes`.

Work in progress: the data layer (`nrsfm_models.data`) is in place; models, losses, metrics,
training and the CLI follow in their own modules.
"""
