"""Every compared method, run on the same features against the same ground truth.

``conf/methods/default.yaml`` lists the methods a run compares; each entry builds
one :class:`Method` and its key is the method's name:

- ``multi_scale``: the learned heads, verified coarse to fine (``conf/verification``).
- ``multi_scale_paper``: Algorithm 2 of Chen et al. 2016 as written, learned heads.
- ``multi_scale_euclidean``: the default verification on PCA features, no learning.
- ``single_scale``: the smallest scale alone (Algorithm 1), learned heads, with
  ``single_scale_s<S>`` for each scale and ``single_scale_best``, the scale chosen
  by AUC on the query's ground truth (an oracle).
- ``nearest_neighbour``: single-frame nearest neighbour on PCA features;
  ``nearest_neighbour_learned``: on the finest scale's first learned head;
  ``nearest_neighbour_spearman``: on PCA features by Spearman rank correlation (HOUP's rule).
- ``seqslam``: SeqSLAM on its own preprocessed images (``conf/baselines``).
- ``svm_multi_scale``, ``svm_single_scale``: arrays of SVMs per scale with cross-scale
  coherence (Chen et al. 2014), all scales / the finest alone (``conf/svm``).
"""

from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs, build_inputs
from mspr_torch.methods.multi_scale import MultiScale
from mspr_torch.methods.nearest import NearestNeighbour
from mspr_torch.methods.results import MethodOutput, MethodResult, OracleChoice, SequencePlotData
from mspr_torch.methods.seqslam import SeqSLAMBaseline
from mspr_torch.methods.single_scale import SingleScales
from mspr_torch.methods.spearman import SpearmanNearestNeighbour
from mspr_torch.methods.suite import MethodRun, run_methods
from mspr_torch.methods.svm import SVMArrays

__all__ = [
    "Method",
    "MethodInputs",
    "MethodOutput",
    "MethodResult",
    "MethodRun",
    "MultiScale",
    "NearestNeighbour",
    "OracleChoice",
    "SeqSLAMBaseline",
    "SequencePlotData",
    "SVMArrays",
    "SingleScales",
    "SpearmanNearestNeighbour",
    "build_inputs",
    "run_methods",
]
