"""Lightning training glue for :mod:`dlsr_torch` (the library itself never imports lightning).

* :class:`~train.datamodule.CornellDataModule`: one outer fold of Cornell rectangle crops.
* :class:`~train.module.DLSRRecognitionModule`: the recognition pipeline, one stage per epoch.
* ``python -m train fit --config configs/recognition/<learner>_<coder>.yaml`` (LightningCLI).
"""

from train.datamodule import CornellDataModule
from train.module import DLSRRecognitionModule

__all__ = ["CornellDataModule", "DLSRRecognitionModule"]
