"""Eq. 2-5 and the window scores against plain loops written from the equations."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.svm import (
    best_match,
    coherence,
    cut_segments,
    finest_map,
    normalise_firing,
    query_windows,
    recognise,
    to_finest,
    window_aligned,
    window_mean,
)

N_REF, N_QUERY = 36, 23
SIZES = (3, 6, 9)  # nested 1:2:3, like 200, 400, 600 m


def _sparse_scores(gen, q, n):
    """Non-negative (q, n) scores with many exact zeros (SVMs that do not fire)."""
    x = torch.rand(q, n, generator=gen, dtype=torch.float64)
    return torch.where(x > 0.6, x, torch.zeros_like(x))


def _loop_firing(window):
    """Eq. 2 by hand: each row divided by its sum; an all-zero row stays zero."""
    out = [[0.0] * len(window[0]) for _ in window]
    for i, row in enumerate(window):
        total = sum(row)
        for j, v in enumerate(row):
            out[i][j] = v / total if total > 0 else 0.0
    return out


def _loop_to_finest(firing, coarse, fine, mode):
    """Eq. 3 by hand. copy: fine segment f takes the overlap-weighted mean of the coarse
    segments over it; share: each coarse score is spread over its frames, f sums its frames'."""
    out = []
    for row in firing:
        mapped = []
        for f in range(fine.n_segments):
            frames = range(int(fine.starts[f]), int(fine.ends[f]))
            if mode == "copy":
                mapped.append(sum(row[int(coarse.labels[r])] for r in frames) / len(frames))
            else:
                mapped.append(sum(row[int(coarse.labels[r])] / int(coarse.lengths[int(coarse.labels[r])])
                                  for r in frames))
        out.append(mapped)
    return out


def _loop_best(mapped):
    """Eq. 4-5 by hand: coherent where every scale is positive; argmax of the sum among them."""
    index, conf = [], []
    for i in range(len(mapped[0])):
        best, best_j = None, -1
        for j in range(len(mapped[0][0])):
            if all(m[i][j] > 0 for m in mapped):
                total = sum(m[i][j] for m in mapped)
                if best is None or total > best:
                    best, best_j = total, j
        index.append(best_j)
        conf.append(0.0 if best is None else best)
    return index, conf


@pytest.mark.parametrize("mode", ["copy", "share"])
@pytest.mark.parametrize("sizes", [SIZES, (3, 5, 8)])  # nested, and not
def test_eq2_to_eq5_equal_plain_loops(mode, sizes):
    gen = torch.Generator().manual_seed(3)
    segs = [cut_segments(N_REF, s) for s in sizes]
    windows = [_sparse_scores(gen, 11, sg.n_segments) for sg in segs]
    windows[0][4] = 0  # a window where no SVM fires: no answer
    firing = [normalise_firing(w) for w in windows]
    for f, w in zip(firing, windows):
        assert torch.allclose(f, torch.tensor(_loop_firing(w.tolist()), dtype=torch.float64))
    mapped = [firing[0]] + [to_finest(f, finest_map(sg, segs[0], mode)) for f, sg in zip(firing[1:], segs[1:])]
    for f, m, sg in zip(firing[1:], mapped[1:], segs[1:]):
        want = _loop_to_finest(f.tolist(), sg, segs[0], mode)
        assert torch.allclose(m, torch.tensor(want, dtype=torch.float64))
        if mode == "share":  # every answered row still sums to one over the finest segments
            assert torch.allclose(m.sum(1)[f.sum(1) > 0], torch.ones(1, dtype=torch.float64))
    index, conf, ranked = best_match(mapped, top_k=3)
    want_index, want_conf = _loop_best([m.tolist() for m in mapped])
    assert index.tolist() == want_index
    assert torch.allclose(conf, torch.tensor(want_conf, dtype=torch.float64))
    assert index[4] == -1 and (ranked[4] == -1).all()
    assert (index >= 0).sum() >= 3, "the case must exercise answered windows too"
    ok = coherence(mapped)
    for i in range(ok.shape[0]):  # every ranked segment is coherent, in decreasing summed firing
        total = sum(m[i] for m in mapped)
        kept = [j for j in ranked[i].tolist() if j >= 0]
        assert all(ok[i, j] for j in kept)
        assert [total[j] for j in kept] == sorted((total[j] for j in kept), reverse=True)


def test_finest_map_of_non_nested_scales_is_the_overlap_mean():
    fine, coarse = cut_segments(20, 4), cut_segments(20, 6)  # 6 is no multiple of 4
    w = finest_map(coarse, fine)
    assert torch.allclose(w.sum(0), torch.ones(fine.n_segments, dtype=torch.float64))
    # fine segment 1 covers frames 4..7: frames 4, 5 in coarse 0, frames 6, 7 in coarse 1
    assert w[:, 1].tolist()[:2] == [0.5, 0.5]
    shared = finest_map(coarse, fine, "share")
    assert torch.allclose(shared.sum(1), torch.ones(coarse.n_segments, dtype=torch.float64))
    assert shared[0, :2].tolist() == [4 / 6, 2 / 6]  # coarse 0 (frames 0..5) over fine 0 and 1


def test_window_scores_equal_plain_loops():
    gen = torch.Generator().manual_seed(1)
    seg = cut_segments(N_REF, 6)
    scores = torch.rand(N_QUERY, seg.n_segments, generator=gen, dtype=torch.float64)
    anchors = torch.tensor([0, 2, 5, 11, 22])
    mean = window_mean(scores, anchors, 6)
    aligned = window_aligned(scores, seg.labels, anchors, 6)
    for a_i, t in enumerate(anchors.tolist()):
        frames = range(max(0, t - 5), t + 1)
        for j in range(seg.n_segments):
            assert mean[a_i, j].item() == pytest.approx(sum(scores[u, j].item() for u in frames) / len(frames))
        for r in range(N_REF):
            pairs = [(t - u, r - u) for u in range(6) if t - u >= 0 and r - u >= 0]
            want = sum(scores[q, seg.labels[rr]].item() for q, rr in pairs) / len(pairs)
            assert aligned[a_i, r].item() == pytest.approx(want)


@pytest.mark.parametrize("aggregation", ["mean", "aligned"])
@pytest.mark.parametrize("mode", ["disjoint", "sliding"])
def test_answers_are_the_aligned_reference_frames(aggregation, mode):  # finest="copy"
    """Each query frame's answer: the frame at its own position in the matched segment."""
    gen = torch.Generator().manual_seed(7)
    segs = [cut_segments(N_REF, s) for s in SIZES]
    scores = [_sparse_scores(gen, N_QUERY, sg.n_segments) for sg in segs]
    win = query_windows(N_QUERY, SIZES[0], mode)
    match = recognise(scores, segs, win, aggregation, [3], top_k=2)[3]
    for t in range(N_QUERY):
        a = int(win.of_frame[t])
        anchor = int(win.anchors[a])
        mapped = []
        for p, sg in enumerate(segs):
            if aggregation == "mean":
                w = window_mean(scores[p], torch.tensor([anchor]), sg.size)
                f = normalise_firing(w)
                mapped.append(f if p == 0 else to_finest(f, finest_map(sg, segs[0])))
            else:
                mapped.append(normalise_firing(window_aligned(scores[p], sg.labels, torch.tensor([anchor]), sg.size)))
        j, conf = _loop_best([m.tolist() for m in mapped])
        if j[0] < 0:
            assert match.index[t] == -1 and match.cost[t] == float("inf")
            continue
        if aggregation == "mean":
            pos = t - int(win.starts[a])
            want = min(int(segs[0].starts[j[0]]) + pos, int(segs[0].ends[j[0]]) - 1)
        else:
            want = max(0, j[0] - (anchor - t))
        assert match.index[t] == want, t
        assert match.cost[t].item() == pytest.approx(-conf[0])
    if mode == "disjoint":  # every frame of a query segment shares its segment's answer
        assert win.anchors.tolist() == [2, 5, 8, 11, 14, 17, 20, 22]  # 23 = 7 x 3 + a 2-frame segment


def test_disjoint_answers_of_an_aligned_query_are_exact():
    """A query that is the reference, scored by perfect SVMs, is answered frame for frame."""
    segs = [cut_segments(N_REF, s) for s in SIZES]
    scores = [torch.nn.functional.one_hot(sg.labels, sg.n_segments).to(torch.float64) for sg in segs]
    match = recognise(scores, segs, query_windows(N_REF, SIZES[0], "disjoint"), "mean", [1, 3])
    assert match[3].index.tolist() == list(range(N_REF))
    assert match[1].index.tolist() == list(range(N_REF))
