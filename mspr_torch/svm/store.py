"""Trained SVM arrays kept by what they were trained on, so a run trains each one once.

An array's key names its scale and hashes everything its training saw: the reference
features, the segments and the training settings. Reloaded from a checkpoint, an array
is used only where the key matches (same reference, same settings); otherwise it is
trained again. The store is a plain dict of tensors and numbers (checkpoint data).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import MutableMapping
from typing import Any

import torch

from mspr_torch.svm.arrays import STATE_FORMAT, SVMArray
from mspr_torch.svm.segments import Segments
from mspr_torch.svm.settings import SVMSettings
from mspr_torch.svm.training import train_array

log = logging.getLogger(__name__)


def array_key(features: torch.Tensor, segments: Segments, settings: SVMSettings) -> str:
    """``"<scale>-<hash>"`` of the (R, P) features, the segments and the training settings."""
    h = hashlib.sha256()
    f = features.detach().to("cpu", torch.float64).contiguous()
    h.update(f"{tuple(f.shape)}".encode())
    h.update(f.numpy().tobytes())
    h.update(segments.ends.numpy().tobytes())
    training = {
        "format": STATE_FORMAT, "negatives": settings.negatives, "n_adjacent": settings.n_adjacent,
        "c_grid": list(settings.c_grid), "gamma_grid": list(settings.gamma_grid),
        "cv_folds": settings.cv_folds, "platt": settings.score == "probability",
    }
    h.update(json.dumps(training, sort_keys=True).encode())
    return f"{segments.name}-{h.hexdigest()[:16]}"


class ArrayStore:
    """Arrays by key over a plain dict (the checkpoint's, or a private one).

    Args:
        states: key -> :meth:`SVMArray.state`; new arrays are added to it.
    """

    def __init__(self, states: MutableMapping[str, Any] | None = None) -> None:
        self.states = {} if states is None else states
        self._arrays: dict[str, SVMArray] = {}

    def get(self, features: torch.Tensor, segments: Segments, settings: SVMSettings) -> SVMArray:
        """The array of this scale: from the store when trained on the same, else trained now."""
        key = array_key(features, segments, settings)
        if key in self._arrays:
            return self._arrays[key]
        array = None
        if key in self.states:
            try:
                array = SVMArray.from_state(self.states[key])
                log.info("scale %s: SVM array from the store (%d SVMs, trained earlier)", segments.name, array.n_svms)
            except (ValueError, KeyError) as err:
                log.warning("scale %s: stored SVM array unusable (%s); training again", segments.name, err)
        if array is None:
            array = train_array(features, segments, settings)
            self.states[key] = array.state()
        self._arrays[key] = array
        return array
