"""The paper's network: single-frame predictor, context layer (Gated Toeplitz Unit), GPA layer."""
from .canonical import CanonicalizationNet
from .context import ContextLayer
from .pipeline import NRSfMNet
from .predictor import C3DPOPredictor
from .toeplitz import Gtu, Rpe, Tno

__all__ = ["C3DPOPredictor", "CanonicalizationNet", "ContextLayer", "Gtu", "NRSfMNet", "Rpe", "Tno"]
