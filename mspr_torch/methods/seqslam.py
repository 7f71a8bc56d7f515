"""SeqSLAM (Milford & Wyeth 2012) on its own preprocessed images."""

from __future__ import annotations

from mspr_torch.baselines import SeqSLAM
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult


class SeqSLAMBaseline(Method):
    """The SeqSLAM baseline on the pair's images (not on the shared features).

    Args:
        seqslam: the configured :class:`~mspr_torch.baselines.SeqSLAM` (``conf/baselines``),
            or None to leave SeqSLAM out (``~baselines`` on the command line).
    """

    def __init__(self, *, seqslam: SeqSLAM | None) -> None:
        if seqslam is not None and not isinstance(seqslam, SeqSLAM):
            raise TypeError(f"seqslam must be a SeqSLAM, got {type(seqslam).__name__}")
        self.seqslam = seqslam

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        if self.seqslam is None:
            return MethodOutput(())
        pair = inputs.pair
        match = self.seqslam.match_routes(pair.reference, pair.query, device=inputs.device)
        return MethodOutput((MethodResult(name, match.cpu()),))
