"""The learning side: SUGAR's point-cloud model, pre-training, and behaviour cloning (no simulator imports)."""

__version__ = "0.1.0"
