"""Multi-scale verification on GardensPoint and Corridor (PCA of 32x24 thumbnails, Euclidean, M = 1).

Measured (scales 4, 8, 16, 32 frames, end anchors, stride 1; R@100P / AUC):

    pair                       S4 alone       S32 alone (best single)   default (fused)   paper
    GP day_left->day_right     0.025/0.284    0.845/0.845               0.845/0.845       0.025/0.283
    GP day_right->night_right  0.000/0.017    0.095/0.099               0.000/0.033       0.000/0.018
    Corridor ref->query        0.009/0.154    0.721/0.721               0.721/0.721       0.009/0.207

0.845 and 0.721 are ceilings: with end anchors the first 31 query frames have no
32-frame window and count as missed, and every answered frame is correct. The default
beats the smallest scale on every pair but only ties the longest single window (it
weights each scale by its length); at night this simple feature is nearly blind and
the fused score stays at R@100P 0 while S32 alone reaches 0.095.
"""

import logging

import pytest

from mspr_torch.matching import ScaleEmbeddings, SequenceMatcher
from mspr_torch.paths import data_root
from mspr_torch.verification import CoarseToFine
from realdata import PAIRS, pair_features, scores

log = logging.getLogger(__name__)
SIZES = (4, 8, 16, 32)


@pytest.fixture(scope="module", autouse=True)
def _need_data():
    missing = [p for pair in PAIRS.values() for p in pair if not (data_root() / p).is_dir()]
    if missing:
        pytest.skip(f"real datasets missing under {data_root()}: {missing}")


@pytest.mark.parametrize("name,min_r100p", [("gp_day_left_day_right", 0.8),
                                            ("gp_day_right_night_right", 0.0),
                                            ("corridor", 0.65)])
def test_default_verification_not_worse_than_smallest_scale(name, min_r100p):
    q, r, gt = pair_features(name)
    matcher = SequenceMatcher()
    emb = [ScaleEmbeddings(s, q, r) for s in SIZES]
    single = {s: scores(matcher(e).match, gt) for s, e in zip(SIZES, emb)}
    fused = scores(CoarseToFine(matcher=matcher)(emb).match, gt)
    paper = scores(CoarseToFine(mode="paper", fine_margin=0, matcher=matcher)(emb).match, gt)
    best = max(single.values())
    print(f"\n{name}: S{SIZES[0]} {single[SIZES[0]][:2]}  best single {best[:2]}  "
          f"default {fused[:2]}  paper {paper[:2]}")
    assert fused[0] >= single[SIZES[0]][0]
    assert fused[1] >= single[SIZES[0]][1]
    assert fused[0] >= min_r100p
