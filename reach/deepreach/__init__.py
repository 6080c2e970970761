"""DeepReach: the neural HJB-VI solver for state spaces too large for a grid."""

from reach.deepreach.train import DeepReachSettings, hjb_residual, train_value
from reach.deepreach.value import NeuralValue

__all__ = ["DeepReachSettings", "NeuralValue", "hjb_residual", "train_value"]
