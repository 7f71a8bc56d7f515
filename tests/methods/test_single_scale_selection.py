"""The single-scale window chosen on the reference alone: by its views, never the query."""

from __future__ import annotations

import numpy as np
import torch

from mspr_torch.data.ground_truth import frame_tolerance_mask
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.heads import HeadBank
from mspr_torch.matching import SequenceMatcher
from mspr_torch.methods import SingleScales, build_inputs
from mspr_torch.scales import Scale

N, DIM = 200, 6


def make(query_seed: int, views: torch.Tensor | None):
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(N, DIM, generator=g).cumsum(0) * 0.2 + torch.randn(N, DIM, generator=g)
    qry = ref + torch.randn(N, DIM, generator=torch.Generator().manual_seed(query_seed))
    frames = np.zeros((N, 1, 1, 3), np.uint8)
    pair = RoutePair("p", Route("r", frames), Route("q", frames), frame_tolerance_mask(N, N, 2), {"frames": 2})
    bank = HeadBank([Scale(size=s, offsets=1) for s in (4, 8, 16)], in_dim=DIM)
    inputs = build_inputs(pair, ref, qry, bank, SequenceMatcher(), torch.device("cpu"), centring="none",
                          reference_views=views)
    return ref, SingleScales().run("single_scale", inputs).results


def selected(results):
    return next(r for r in results if r.name == "single_scale_selected")


def test_view_recall_is_counted_by_hand_and_picks_the_best_window():
    g = torch.Generator().manual_seed(5)
    ref, _ = make(1, None)
    views = (ref + 1.5 * torch.randn(N, DIM, generator=g))[None]  # hard views: windows differ
    _, results = make(1, views)
    sel = selected(results)
    acc = sel.extra["view_recall_at_100p"]
    # by hand for one window: match the view against the reference, count answers within 2 frames
    matcher = SequenceMatcher()
    from mspr_torch.matching import ScaleEmbeddings

    m = matcher(ScaleEmbeddings(8, views[0][None], ref[None])).match
    right = [(float(c), bool(i >= 0 and abs(int(i) - q) <= 2)) for q, (i, c) in enumerate(zip(m.index, m.cost))]
    # by hand: accept in cost order until the first wrong answer; unanswered frames are missed
    ranked = sorted((c, ok) for c, ok in right if c != float("inf"))
    first_wrong = next((c for c, ok in ranked if not ok), float("inf"))
    hand = sum(1 for c, ok in ranked if ok and c < first_wrong) / N
    assert abs(acc["s8"] - hand) < 1e-4
    assert 0 < hand < 1  # the views are hard enough to tell windows apart
    best = max(acc.values())
    assert acc[f"s{sel.extra['window_length']}"] >= best - 0.005
    # the selected result is that window's own result
    same = next(r for r in results if r.name == f"single_scale_s{sel.extra['window_length']}")
    assert torch.equal(sel.match.index, same.match.index)


def test_the_choice_never_depends_on_the_query():
    g = torch.Generator().manual_seed(5)
    ref, _ = make(1, None)
    views = (ref + 1.5 * torch.randn(N, DIM, generator=g))[None]
    a, b = selected(make(1, views)[1]), selected(make(2, views)[1])
    assert a.extra == b.extra  # same window and view accuracies with another query


def test_ties_go_to_the_longer_window():
    chooser = SingleScales()
    assert chooser.choose({4: 1.0, 8: 0.998, 16: 0.99}) == 8
    assert chooser.choose({4: 0.9, 8: 0.95, 16: 0.7}) == 8


def test_without_views_there_is_no_selected_result():
    _, results = make(1, None)
    assert "single_scale_selected" not in [r.name for r in results]
