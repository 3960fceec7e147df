"""Learned models of a DAN (nn.Module; parameters live here only): they turn the map, goal and
observation into the named tensors the algorithms consume (T kernels, R, Z likelihoods, bits)."""

from dan.training.models.controller import LSTMController
from dan.training.models.observation import ObservationModel, bits_distribution
from dan.training.models.reward import RewardModel
from dan.training.models.transition import HeterogeneousTransition, HomogeneousTransition
from dan.training.models.unstructured import UnstructuredNet
from dan.training.models.vision import VisionCNN

__all__ = ["LSTMController", "ObservationModel", "bits_distribution", "RewardModel", "HeterogeneousTransition",
           "HomogeneousTransition", "UnstructuredNet", "VisionCNN"]
