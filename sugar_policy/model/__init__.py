"""The SUGAR policy as one self-contained package: configuration (``config``), modelling (``policy``,
``transformer``, ``grouping``, ``text``), the processor from env observations to model input (``processor``,
``batch``) and the files it lives in (``pretrained``). Nothing here imports the simulator."""

from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import PRESETS, ModelConfig, TextConfig
from sugar_policy.model.policy import PolicyOutput, SugarPolicy

__all__ = ["PRESETS", "ModelConfig", "PolicyBatch", "PolicyOutput", "SugarPolicy", "TextConfig"]
