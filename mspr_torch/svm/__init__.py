"""Arrays of SVMs per spatial scale with cross-scale coherence (Chen, Jacobson, Milford
et al., "Multi-scale bio-inspired place recognition", ICRA 2014; the same system in
Milford et al.'s RatSLAM review).

- :mod:`~mspr_torch.svm.settings`: every setting, one record (``conf/svm``).
- :mod:`~mspr_torch.svm.segments`: reference segments, query windows, the finest-scale map.
- :mod:`~mspr_torch.svm.training`: one RBF SVC per segment, C and gamma by cross-validation
  on the reference.
- :mod:`~mspr_torch.svm.arrays`: an array as tensors, its decision function in torch.
- :mod:`~mspr_torch.svm.firing`: Eq. 2-5 (firing, finest scale, coherence, best match).
- :mod:`~mspr_torch.svm.recognition`: query traverse -> one answer per query index.
- :mod:`~mspr_torch.svm.store`: trained arrays by what they were trained on (checkpointed).
"""

from mspr_torch.svm.arrays import SVMArray
from mspr_torch.svm.firing import best_match, coherence, normalise_firing, to_finest, window_aligned, window_mean
from mspr_torch.svm.recognition import frame_scores, recognise
from mspr_torch.svm.segments import QueryWindows, Segments, cut_segments, finest_map, query_windows
from mspr_torch.svm.settings import SVMSettings
from mspr_torch.svm.store import ArrayStore, array_key
from mspr_torch.svm.training import check_trainable, fold_masks, negative_segments, train_array

__all__ = [
    "ArrayStore",
    "QueryWindows",
    "SVMArray",
    "SVMSettings",
    "Segments",
    "array_key",
    "best_match",
    "check_trainable",
    "coherence",
    "cut_segments",
    "finest_map",
    "fold_masks",
    "frame_scores",
    "negative_segments",
    "normalise_firing",
    "query_windows",
    "recognise",
    "to_finest",
    "train_array",
    "window_aligned",
    "window_mean",
]
