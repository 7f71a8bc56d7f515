"""Target-neighbour and impostor-candidate selection against plain loops."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.heads import select_impostor_candidates, select_nearest_impostors, select_target_neighbours


def loop_targets(x, labels, k):
    n = x.shape[0]
    out = torch.full((n, k), -1, dtype=torch.long)
    for i in range(n):
        cands = [(float(((x[i] - x[j]) ** 2).sum()), j) for j in range(n)
                 if j != i and labels[j] == labels[i]]
        cands.sort()
        for t, (_, j) in enumerate(cands[:k]):
            out[i, t] = j
    return out


def test_select_targets_matches_loop():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(15, 4, generator=g, dtype=torch.float64)
    labels = torch.tensor([0] * 5 + [1] * 2 + [2] * 1 + [3] * 7)
    got = select_target_neighbours(x, labels, 3)
    assert torch.equal(got, loop_targets(x, labels, 3))
    assert (got[5:7, 1:] == -1).all() and (got[7] == -1).all()  # small fields are padded
    # (H, N) labels: per head equals the single-head result
    labels2 = torch.stack([labels, torch.arange(15) // 4])
    both = select_target_neighbours(x, labels2, 3, max_chunk_elements=7)  # forces chunking
    assert torch.equal(both[0], got)
    assert torch.equal(both[1], loop_targets(x, labels2[1], 3))


def test_select_targets_within_fields_of_any_layout():
    # Fields of different sizes, not contiguous in frame order, one frame alone: the
    # per-field search equals the search over all frames.
    g = torch.Generator().manual_seed(7)
    x = torch.randn(40, 5, generator=g, dtype=torch.float64)
    labels = torch.randint(0, 6, (40,), generator=g)
    labels[17] = 9  # a field of one frame: no target
    got = select_target_neighbours(x, labels, 4, max_chunk_elements=50)  # forces field chunks
    assert torch.equal(got, loop_targets(x, labels, 4))
    assert (got[17] == -1).all()


def test_candidate_search_matches_loop():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(20, 3, generator=g, dtype=torch.float64)
    labels = torch.arange(20) // 4
    targets = select_target_neighbours(x, labels, 2)
    margin, slack = 1.0, 0.5
    found = select_impostor_candidates(x, labels, targets, margin, slack, max_candidates=20,
                                       max_chunk_elements=30)
    d = torch.cdist(x, x) ** 2
    n_active = 0
    for i in range(20):
        thr = (max(d[i, j] for j in targets[i].tolist()) + margin) * (1 + slack)
        want = sorted((d[i, l].item(), l) for l in range(20) if labels[l] != labels[i] and d[i, l] < thr)
        got = [l for l in found.index[i].tolist() if l >= 0]
        assert got == [l for _, l in want]  # all impostors in the radius, nearest first
        n_active += sum(int(d[i, l] < d[i, j] + margin) for j in targets[i].tolist()
                        for l in range(20) if labels[l] != labels[i])
    assert found.n_active == n_active > 0 and found.n_missed == 0 and found.n_overflow == 0
    # a cap of 2 keeps the 2 nearest and counts the active terms it loses
    capped = select_impostor_candidates(x, labels, targets, margin, slack, max_candidates=2)
    assert capped.index.shape == (20, 2)
    assert torch.equal(capped.index, found.index[:, :2])
    assert capped.n_overflow > 0 and 0 < capped.n_missed < n_active
    # staleness: the capped set judged as "previous" misses exactly what it misses now
    again = select_impostor_candidates(x, labels, targets, margin, slack, 20, previous=capped.index)
    assert again.n_missed_previous == capped.n_missed


def test_candidate_search_counts_capped_rows_and_staleness_like_a_loop():
    g = torch.Generator().manual_seed(8)
    x = torch.randn(30, 3, generator=g, dtype=torch.float64)
    labels = torch.stack([torch.arange(30) // 5, (torch.arange(30) + 2) // 5])
    targets = select_target_neighbours(x, labels, 2)
    margin, slack, cap = 1.0, 0.3, 3
    prev = torch.randint(-1, 30, (2, 30, 4), generator=g)
    found = select_impostor_candidates(x.expand(2, -1, -1), labels, targets, margin, slack, cap, previous=prev,
                                       max_chunk_elements=100)
    d = torch.cdist(x, x) ** 2
    n_active = n_missed = n_prev = n_over = 0
    for h in range(2):
        for i in range(30):
            tj = [j for j in targets[h, i].tolist() if j >= 0]
            imp = [l for l in range(30) if labels[h, l] != labels[h, i]]
            radius = (max(d[i, j] for j in tj) + margin) * (1 + slack)
            inside = sorted((d[i, l].item(), l) for l in imp if d[i, l] < radius)
            n_over += len(inside) > cap
            kept = [l for _, l in inside[:cap]]
            assert [l for l in found.index[h, i].tolist() if l >= 0] == kept
            for j in tj:
                for l in imp:
                    if d[i, l] < d[i, j] + margin:
                        n_active += 1
                        n_missed += l not in kept
                        n_prev += l not in prev[h, i].tolist()
    assert n_over > 0 and n_missed > 0
    assert (found.n_active, found.n_missed, found.n_missed_previous, found.n_overflow) == (
        n_active, n_missed, n_prev, n_over)


def test_targets_only_among_allowed_frames():
    # frames 0..9 are originals, 10..19 other views of them: targets are originals only
    g = torch.Generator().manual_seed(3)
    x = torch.randn(20, 4, generator=g, dtype=torch.float64)
    labels = torch.arange(20) % 10 // 5  # two fields in each view
    allowed = torch.arange(20) < 10
    got = select_target_neighbours(x, labels, 2, allowed=allowed)
    for i in range(20):
        cands = sorted((float(((x[i] - x[j]) ** 2).sum()), j) for j in range(10)
                       if j != i and labels[j] == labels[i])
        assert got[i].tolist() == [j for _, j in cands[:2]]
    with pytest.raises(ValueError, match="allowed must be"):
        select_target_neighbours(x, labels, 2, allowed=torch.ones(19, dtype=torch.bool))


def loop_nearest_impostors(emb, labels, targets, k_cap, database):
    n = emb.shape[0]
    out = torch.full((n, k_cap), -1, dtype=torch.long)
    for i in range(n):
        if not (targets[i] >= 0).any():
            continue
        cands = sorted((float(((emb[i] - emb[j]) ** 2).sum()), j) for j in range(n)
                       if database[j] and labels[j] != labels[i])
        for t, (_, j) in enumerate(cands[:k_cap]):
            out[i, t] = j
    return out


def test_nearest_impostors_match_loop_and_count_overflow():
    g = torch.Generator().manual_seed(5)
    emb = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    labels = torch.stack([torch.arange(30) // 6, torch.arange(30) // 10])
    database = torch.arange(30) % 3 != 2  # every third frame is only an anchor
    x_targets = torch.stack([select_target_neighbours(emb[h], labels[h], 2, allowed=database) for h in range(2)])
    found = select_nearest_impostors(emb, labels, x_targets, margin=1.0, max_candidates=4, database=database,
                                     max_chunk_elements=50)  # forces chunking
    for h in range(2):
        assert torch.equal(found.index[h], loop_nearest_impostors(emb[h], labels[h], x_targets[h], 4, database))
    # exact counts of the active terms among the kept candidates and of the rows cut by the cap
    active = overflow = 0
    for h in range(2):
        for i in range(30):
            d_t = [float(((emb[h, i] - emb[h, j]) ** 2).sum()) for j in x_targets[h, i] if j >= 0]
            kept = [float(((emb[h, i] - emb[h, j]) ** 2).sum()) for j in found.index[h, i] if j >= 0]
            active += sum(dl < dt + 1.0 for dl in kept for dt in d_t)
            overflow += bool(d_t) and len(kept) == 4 and kept[-1] < max(d_t) + 1.0
    assert (found.n_active, found.n_overflow, found.n_missed) == (active, overflow, None)
    assert set(found.index[found.index >= 0].tolist()) <= set(database.nonzero().squeeze(1).tolist())


def test_nearest_impostors_with_a_field_outside_the_database_and_staleness_like_a_loop():
    g = torch.Generator().manual_seed(6)
    emb = torch.randn(2, 24, 3, generator=g, dtype=torch.float64)
    labels = torch.stack([torch.arange(24) // 4, torch.arange(24) // 8])
    database = torch.ones(24, dtype=torch.bool)
    database[4:8] = False  # head 0's field 1 has no database frame (its own field is masked by comparison)
    x_targets = torch.stack([select_target_neighbours(emb[h], labels[h], 2) for h in range(2)])
    previous = torch.randint(-1, 24, (2, 24, 3), generator=g)
    found = select_nearest_impostors(emb, labels, x_targets, margin=1.0, max_candidates=3, database=database,
                                     max_chunk_elements=40, previous=previous)
    missed = 0
    for h in range(2):
        assert torch.equal(found.index[h], loop_nearest_impostors(emb[h], labels[h], x_targets[h], 3, database))
        for i in range(24):
            d_t = [float(((emb[h, i] - emb[h, j]) ** 2).sum()) for j in x_targets[h, i] if j >= 0]
            for j in found.index[h, i].tolist():
                if j >= 0 and j not in previous[h, i].tolist():
                    d_l = float(((emb[h, i] - emb[h, j]) ** 2).sum())
                    missed += sum(d_l < dt + 1.0 for dt in d_t)
    assert missed > 0
    assert found.n_missed_previous == missed
    assert select_nearest_impostors(emb, labels, x_targets, 1.0, 3, database).n_missed_previous is None
    with pytest.raises(ValueError, match="previous must be"):
        select_nearest_impostors(emb, labels, x_targets, 1.0, 3, database, previous=previous[:, :5])


def test_nearest_impostors_of_identical_heads_share_one_block_like_a_loop():
    g = torch.Generator().manual_seed(7)
    one = torch.randn(20, 3, generator=g, dtype=torch.float64)
    emb = one.expand(3, -1, -1).contiguous()  # heads at their common start
    labels = torch.stack([torch.arange(20) // 4, torch.arange(20) // 5, torch.arange(20) // 10])
    database = torch.arange(20) % 4 != 3
    x_targets = torch.stack([select_target_neighbours(one, labels[h], 2, allowed=database) for h in range(3)])
    found = select_nearest_impostors(emb, labels, x_targets, 1.0, 3, database, max_chunk_elements=30)
    for h in range(3):  # one shared distance block, each head's own fields masked
        assert torch.equal(found.index[h], loop_nearest_impostors(emb[h], labels[h], x_targets[h], 3, database))
    assert not torch.equal(found.index[0], found.index[2])
