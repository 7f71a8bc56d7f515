"""Single-frame nearest neighbour, on PCA features or on one learned head."""

from __future__ import annotations

from mspr_torch.baselines import nearest_neighbour
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult


class NearestNeighbour(Method):
    """Nearest reference frame of every query frame, no sequence.

    Args:
        head: None for the PCA features, "finest" for the first head of the smallest
            scale, or a head key such as "s6_o1"; as single-frame matching uses it
            (:meth:`~mspr_torch.heads.HeadBank.embed_head_single_frame`).
        k: length of the ranked shortlist (recall@K).
    """

    def __init__(self, *, head: str | None = None, k: int = 5) -> None:
        self.head = head
        self.k = int(k)

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        if self.head is None:
            match = nearest_neighbour(inputs.query, inputs.reference, k=self.k)
            return MethodOutput((MethodResult(name, match.cpu()),))
        bank = inputs.bank
        key = bank.keys[0] if self.head == "finest" else self.head
        if key not in bank.keys:
            raise ValueError(f"head {self.head!r} is not in the bank; heads are {list(bank.keys)}")
        match = nearest_neighbour(bank.embed_head_single_frame(inputs.query, key),
                                  bank.embed_head_single_frame(inputs.reference, key), k=self.k)
        return MethodOutput((MethodResult(name, match.cpu(), {"head": key}),))
