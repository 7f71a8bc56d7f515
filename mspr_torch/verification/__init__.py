"""Coarse-to-fine multi-scale verification (Chen et al. 2016, §3.6, Algorithm 2).

:class:`CoarseToFine` runs the scales; a combination rule (:mod:`.rules`) decides the
answer and a hierarchy policy (:mod:`.hierarchy`) says which windows are verified with
how many scales.
"""

from mspr_torch.verification.coarse_to_fine import CoarseToFine, MultiScaleMatch
from mspr_torch.verification.hierarchy import (
    AbsentScalesAsZero,
    FullHierarchy,
    GroupZScore,
    PartialConfidence,
    PartialHierarchy,
    RenormalisedMean,
    StoufferZ,
)
from mspr_torch.verification.rules import (
    AgreementFusedRule,
    CoherenceRule,
    CombinationRule,
    FusedRule,
    PaperRule,
    WindowChunk,
)

__all__ = [
    "AbsentScalesAsZero",
    "AgreementFusedRule",
    "CoarseToFine",
    "CoherenceRule",
    "CombinationRule",
    "FullHierarchy",
    "FusedRule",
    "GroupZScore",
    "MultiScaleMatch",
    "PaperRule",
    "PartialConfidence",
    "PartialHierarchy",
    "RenormalisedMean",
    "StoufferZ",
    "WindowChunk",
]
