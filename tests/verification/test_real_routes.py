"""Multi-scale verification on GardensPoint and Corridor (PCA of 32x24 thumbnails, Euclidean, M = 1).

Measured (scales 4, 8, 16, 32 frames, end anchors, stride 1; R@100P / AUC):

    pair                       S4 alone       S32 alone (best single)   default (fused, partial)
    GP day_left->day_right     0.025/0.284    0.845/0.845               0.915/0.964
    GP day_right->night_right  0.000/0.017    0.095/0.099               0.000/0.033
    Corridor ref->query        0.009/0.154    0.721/0.721               0.793/0.895

0.845 and 0.721 are the single 32-frame window's ceilings: with end anchors its first
31 query frames have no window and count as missed, and every answered frame is
correct (Algorithm 2 as written, ``partial=False``, has the same ceiling). The default
verifies those early frames with the scales that fit, so it answers from frame 3 on
and beats the best single window by day and in the corridor. At night this simple
feature is nearly blind and the fused score stays at R@100P 0 while S32 alone reaches
0.095. Algorithm 2 as written (``mode="paper"``, strict) stays at the smallest scale's
level: 0.025/0.283, 0.000/0.018, 0.009/0.207.
"""

import logging

import pytest
from realdata import PAIRS, pair_features, scores

from mspr_torch.matching import ScaleEmbeddings, SequenceMatcher
from mspr_torch.paths import data_root
from mspr_torch.verification import CoarseToFine, FullHierarchy, PaperRule

log = logging.getLogger(__name__)
SIZES = (4, 8, 16, 32)


@pytest.fixture(scope="module", autouse=True)
def _need_data():
    missing = [p for pair in PAIRS.values() for p in pair if not (data_root() / p).is_dir()]
    if missing:
        pytest.skip(f"real datasets missing under {data_root()}: {missing}")


@pytest.mark.parametrize("name,min_r100p,beats_best", [("gp_day_left_day_right", 0.9, True),
                                                       ("gp_day_right_night_right", 0.0, False),
                                                       ("corridor", 0.75, True)])
def test_default_verification(name, min_r100p, beats_best):
    q, r, gt = pair_features(name)
    matcher = SequenceMatcher()
    emb = [ScaleEmbeddings(s, q, r) for s in SIZES]
    single = {s: scores(matcher(e).match, gt) for s, e in zip(SIZES, emb)}
    fused = scores(CoarseToFine(matcher=matcher)(emb).match, gt)
    strict = scores(CoarseToFine(hierarchy=FullHierarchy(), matcher=matcher)(emb).match, gt)
    paper = scores(CoarseToFine(rule=PaperRule(fine_margin=0), hierarchy=FullHierarchy(),
                                matcher=matcher)(emb).match, gt)
    best = max(single.values())
    print(f"\n{name}: S{SIZES[0]} {single[SIZES[0]][:2]}  best single {best[:2]}  "
          f"default {fused[:2]}  strict {strict[:2]}  paper {paper[:2]}")
    assert fused[0] >= single[SIZES[0]][0]
    assert fused[1] >= single[SIZES[0]][1]
    assert fused[0] >= min_r100p
    assert fused[1] >= strict[1]  # the partial hierarchy answers a superset of the frames
    if beats_best:
        assert fused[0] > best[0] and fused[1] > best[1]
