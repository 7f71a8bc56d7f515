"""Speed variants of a real route: nordland_dev summer -> winter, the query re-driven.

The first 1,200 frames of both seasons, Gist, the Euclidean metric (``heads=none``: no
training, so the test measures speed search and stops alone), the default speed search;
the query without positions, re-driven by ``mspr_torch.data.variants``. ``multi_scale``
and the single scales run through the pipeline as a user's ``eval.py`` would.

Measured (R@100P / AUC of ``multi_scale``, the default 144-frame speed profile and
x0.96...1.04 around it): equal speed 0.787 / 0.846; a 20-frame stop at frame 850 with
stops held (the default) 0.790 / 0.849, left as they are (``speed_search.stationary_ratio=0``)
0.220 / 0.805; at 1.33x 0.726 / 0.814 (0.649 / 0.815 with x0.92...1.08 around the
profile). The best single window with the same search: 0.266 / 0.784 on the stop,
0.150 / 0.813 at 1.33x. (With the earlier 48-frame profile: equal 0.797 / 0.866, held
0.800 / 0.868, 1.33x 0.776 / 0.847: on this Euclidean sub-route the longer profile is
worse.) The floors leave about 0.03 for other BLAS roundings; the stop must stay within
0.02 of equal speed (its frames are the equal-speed query's plus 20 repeats). The smooth
0.7-1.4x profile is measured in its own test.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from omegaconf import open_dict

from mspr_torch import pipeline
from tests.conftest import NORDLAND_DIR, require_or_skip
from tests.helpers import compose_config

N_FRAMES = 1200
PAIR = ["dataset=folders", f"dataset.reference_dir={NORDLAND_DIR / 'summer'}",
        f"dataset.query_dir={NORDLAND_DIR / 'winter'}", "dataset.tolerance_frames=2",
        "+dataset.name=nordland", "heads=none", "trainer.enable_progress_bar=false"]
KEEP = ("multi_scale", "single_scale")


def _config(name: str, overrides: list[str], out: Path, variant: dict | None):
    cfg = compose_config(name, [*PAIR, *overrides], out)
    with open_dict(cfg):
        cfg.methods = {k: v for k, v in cfg.methods.items() if k in KEEP}
        if variant is not None:
            cfg.dataset = {"_target_": "mspr_torch.data.variants.load_speed_variant", "base": cfg.dataset,
                           "max_frames": N_FRAMES, "drop_distance": True, **variant}
    return cfg


def _figures(out: Path) -> dict[str, tuple[float, float]]:
    methods = json.loads((out / "metrics.json").read_text())["methods"]
    return {k: (m["recall_at_100p"], m["auc"]) for k, m in methods.items()}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    require_or_skip(NORDLAND_DIR / "summer", "nordland_dev")
    out = tmp_path_factory.mktemp("nordland_train")
    cfg = _config("train", [], out, {"kind": "constant", "speed": 1.0})
    with open_dict(cfg):
        cfg.dataset.drop_distance = False
    pipeline.train(cfg)
    return out / "heads.ckpt"


def _evaluate(checkpoint: Path, tmp_path: Path, name: str, variant: dict, *overrides: str):
    out = tmp_path / name
    pipeline.evaluate(_config("eval", [f"checkpoint={checkpoint}", *overrides], out, variant))
    return _figures(out)


@pytest.mark.slow
def test_nordland_stop_and_constant_speed(checkpoint, tmp_path):
    equal = _evaluate(checkpoint, tmp_path, "equal", {"kind": "constant", "speed": 1.0})
    stop = {"kind": "stop", "stop_frames": 20, "at_frame": 850}  # no summer station within 60 frames
    held = _evaluate(checkpoint, tmp_path, "held", stop)
    kept = _evaluate(checkpoint, tmp_path, "kept", stop, "speed_search.stationary_ratio=0")
    fast = _evaluate(checkpoint, tmp_path, "fast", {"kind": "constant", "speed": 4 / 3})
    ms_equal, ms_held, ms_kept = equal["multi_scale"], held["multi_scale"], kept["multi_scale"]
    assert ms_equal[0] >= 0.75 and ms_equal[1] >= 0.82
    # the stop is held: as good as equal speed, far above leaving it as it is
    assert ms_held[0] >= ms_equal[0] - 0.02 and ms_held[1] >= ms_equal[1] - 0.02
    assert ms_held[0] >= ms_kept[0] + 0.4
    # floors: multi_scale at least the best single window with the same search
    for figures in (held, fast):
        best = figures["single_scale_best"]
        assert figures["multi_scale"][0] >= best[0] and figures["multi_scale"][1] >= best[1]
    assert fast["multi_scale"][0] >= 0.69 and fast["multi_scale"][1] >= 0.79


@pytest.mark.slow
def test_nordland_smooth_speed_profile(checkpoint, tmp_path):
    smooth = {"kind": "smooth", "speed_lo": 0.7, "speed_hi": 1.4, "period_frames": 300}
    gated = _evaluate(checkpoint, tmp_path, "gated", smooth)
    all_windows = _evaluate(checkpoint, tmp_path, "all_windows", smooth, "speed_search.changing_max_frames=null")
    median_only = _evaluate(checkpoint, tmp_path, "median_only", smooth, "speed_search.changing_ratio=null")
    # Measured (R@100P / AUC of multi_scale): along the running median alone 0.031 / 0.114;
    # the grid competing where the profile changes, every window 0.007 / 0.522; there only the
    # windows of at most 48 frames (the default) 0.023 / 0.729; the best single window
    # 0.012 / 0.578, a floor now met. R@100P stays near 0.
    ms = gated["multi_scale"]
    assert ms[1] >= 0.68 and ms[1] >= all_windows["multi_scale"][1] + 0.15
    assert ms[1] >= median_only["multi_scale"][1] + 0.5
    assert ms[1] >= gated["single_scale_best"][1]