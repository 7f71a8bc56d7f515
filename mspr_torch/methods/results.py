"""What a method returns: matches over the original query frames, and plot data.

Methods never evaluate themselves; :mod:`mspr_torch.eval.suite` scores every result
against the ground truth, so all methods are measured the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from mspr_torch.match import Match


@dataclass(frozen=True)
class SequencePlotData:
    """What the sequence figures of a multi-scale method show.

    Attributes:
        space: "frames" or "distance steps" (the index space of the cost matrix).
        cost_matrix: (Q', R') smallest-scale sequence cost of the first head, or None
            when larger than the method's limit.
        cost_matrix_matches: per label (Q',) long reference indices in that space.
        per_scale_index: per scale key ("s24") (Q,) long each scale's own hypothesis,
            mapped to the original frames, smallest scale first.
    """

    space: str
    cost_matrix: torch.Tensor | None
    cost_matrix_matches: Mapping[str, torch.Tensor]
    per_scale_index: Mapping[str, torch.Tensor]


@dataclass(frozen=True)
class MethodResult:
    """One named result of a method.

    Attributes:
        name: the ``metrics.json`` key (e.g. ``multi_scale``).
        match: the Match over the Q original query frames (on CPU).
        extra: extra ``metrics.json`` keys of this result (e.g. ``window_length``).
        headline: shown in the console table and the plots (False: metrics.json only).
        plots: sequence plot data, for the methods that draw them.
    """

    name: str
    match: Match
    extra: Mapping[str, Any] = field(default_factory=dict)
    headline: bool = True
    plots: SequencePlotData | None = None


@dataclass(frozen=True)
class OracleChoice:
    """A result picked after evaluation: the candidate with the highest AUC on the query.

    It uses the query's ground truth, which a deployed system does not have, so it is
    an oracle baseline and is labelled as one.

    Attributes:
        name: the ``metrics.json`` key of the chosen copy (e.g. ``single_scale_best``).
        candidates: names of the results to choose from, in order (ties: the first).
    """

    name: str
    candidates: tuple[str, ...]


@dataclass(frozen=True)
class MethodOutput:
    """Everything one method produced: its results and any oracle choices among them."""

    results: tuple[MethodResult, ...]
    oracle_choices: tuple[OracleChoice, ...] = ()
