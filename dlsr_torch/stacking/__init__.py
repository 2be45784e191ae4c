"""Greedy stacking of DLSR layers into deeper feature networks (hierarchical matching pursuit)."""

from dlsr_torch.stacking.layer import DictionaryLayer, LayerConfig
from dlsr_torch.stacking.stack import StackedDLSR, StackedRecognizer

__all__ = ["LayerConfig", "DictionaryLayer", "StackedDLSR", "StackedRecognizer"]
