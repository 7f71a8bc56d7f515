"""When the trainer searches the impostor candidates again (the active-set refresh).

Steps between two dense searches evaluate hinges on the candidate set of the latest
search only (:mod:`mspr_torch.heads.neighbours`); the set is exact while no active
impostor is missing from it, and each search measures how stale the set it replaces
had become (``ImpostorCandidates.n_missed_previous``). With a ``tolerance`` the interval
between searches follows that measurement: it doubles while the replaced set missed
at most that fraction of the active hinge terms, and halves otherwise. Steps are then
an approximation whose error is the measured fraction, exact where it is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

from mspr_torch.heads.neighbours import ImpostorCandidates


@dataclass(frozen=True)
class RefreshSchedule:
    """Epochs between dense impostor-candidate searches, fixed or adapted.

    The trainer also searches at the start of training and on resume.

    Attributes:
        every: epochs between searches; the first interval when ``tolerance`` is set.
        tolerance: None: a fixed interval of ``every`` epochs. A fraction in [0, 1]:
            after each search the interval doubles (up to ``max_every``) when the set
            it replaces missed at most this fraction of the active hinge terms
            (``n_missed_previous / n_active``), and halves (down to 1) otherwise.
        max_every: the longest adapted interval, in epochs (>= ``every``; unused
            without ``tolerance``).
    """

    every: int = 1
    tolerance: float | None = None
    max_every: int = 8

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1 (epochs), got {self.every}")
        if self.tolerance is not None and not 0.0 <= self.tolerance <= 1.0:
            raise ValueError(f"tolerance must be in [0, 1] or None, got {self.tolerance}")
        if self.tolerance is not None and self.max_every < self.every:
            raise ValueError(f"max_every must be >= every={self.every}, got {self.max_every}")

    def is_due(self, epoch: int, last_search_epoch: int, interval: int) -> bool:
        """Whether epoch ``epoch`` starts with a search.

        Args:
            epoch: the epoch about to start.
            last_search_epoch: epoch of the latest search; negative for none yet.
            interval: the current interval (:meth:`next_interval`, ``every`` at first).
        """
        return last_search_epoch < 0 or epoch - last_search_epoch >= interval

    def next_interval(self, interval: int, found: ImpostorCandidates) -> int:
        """The interval after a search that found ``found`` (unchanged when not adapting).

        Args:
            interval: the interval in use up to this search.
            found: the search's result; ``n_missed_previous`` measures how stale the set
                it replaces had become (None for the first search: no change).
        """
        if self.tolerance is None or found.n_missed_previous is None:
            return interval
        stale = found.n_missed_previous / max(1, found.n_active)
        if stale <= self.tolerance:
            return min(max(1, self.max_every), 2 * interval)
        return max(1, interval // 2)
