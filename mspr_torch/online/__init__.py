"""Online localisation: the streaming :class:`Localiser` a robot runs frame by frame."""

from mspr_torch.online.localiser import Localiser, StepResult

__all__ = ["Localiser", "StepResult"]
