"""Safe loading of nerfstudio checkpoints under torch >= 2.6 (``weights_only=True`` by default)."""

from __future__ import annotations

import importlib

import numpy as np


def checkpoint_safe_globals() -> list:
    """numpy scalar types that nerfstudio checkpoints hold (step counters, scheduler state).

    torch >= 2.6 unpickles with ``weights_only=True``, which nerfstudio 1.1.5's ``eval_load_checkpoint`` does not
    override; allowlisting these (``torch.serialization.safe_globals``) keeps the safe unpickler instead of turning
    it off.
    """
    try:  # numpy >= 2
        multiarray = importlib.import_module("numpy._core.multiarray")
    except ImportError:  # numpy 1.x
        multiarray = importlib.import_module("numpy.core.multiarray")
    kinds = (np.float64, np.float32, np.int64, np.int32, np.bool_)
    return [multiarray.scalar, np.dtype, *(type(np.dtype(kind)) for kind in kinds)]
