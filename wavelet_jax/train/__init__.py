"""Training: configs are checked, data recorded if missing, seeds trained in parallel, resumable.

``train_and_evaluate(config, workdir)`` is the whole run (``train.py`` is a thin shell over it).
"""

from wavelet_jax.train.config import ConfigError
from wavelet_jax.train.loop import NonFiniteLossError, train_and_evaluate

__all__ = ["ConfigError", "NonFiniteLossError", "train_and_evaluate"]
