"""Per-frame latency of the streaming Localiser, against the batch figure per frame.

A reference of ``--n`` frames (3,576 by default) with 20 heads (5 scales x 4 offsets,
sizes 6..96) on P-d features; the query frames are images of 48x64 (Gist's working
size) so that features are included: backbone (Gist by default), PCA, centring, one
distance row per head, the window sums and the verification of the current window.

The batch figure is the default ``MultiScale`` method on the same reference and Q
query frames at equal speed (the matching the localiser streams), divided by Q. With
``--speed-search``, the localiser under the default speed hypotheses (17 constant speeds
and 5 along the profile; the answers of a hypothesis that reached no new step are
reused) and the batch run with speed search are printed beside it. Times are medians; compare ratios within one run (shared machines are noisy).

    python benchmarks/bench_localise.py [--n 3576] [--dim 64] [--frames 300] [--device cpu|cuda] [--threads 2] [--quick]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mspr_torch.data.route import Route, RoutePair  # noqa: E402
from mspr_torch.features.gist import Gist  # noqa: E402
from mspr_torch.features.pca import PCA  # noqa: E402
from mspr_torch.heads import HeadBank  # noqa: E402
from mspr_torch.matching import SequenceMatcher, SpeedSearch  # noqa: E402
from mspr_torch.methods import MultiScale, build_inputs  # noqa: E402
from mspr_torch.online import Localiser  # noqa: E402
from mspr_torch.scales import Scale  # noqa: E402
from mspr_torch.verification import CoarseToFine  # noqa: E402

SIZES = (6, 12, 24, 48, 96)


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=3576, help="reference frames")
    ap.add_argument("--dim", type=int, default=64, help="PCA dimension P")
    ap.add_argument("--frames", type=int, default=300, help="streamed query frames timed")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--speed-search", action="store_true",
                    help="also time streaming and the batch run with speed search")
    ap.add_argument("--quick", action="store_true", help="a small reference, few frames (a smoke run)")
    args = ap.parse_args()
    if args.quick:
        args.n, args.dim, args.frames = 400, 16, 40
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    g = torch.Generator().manual_seed(0)
    n, p = args.n, args.dim

    backbone = Gist(image_size=(48, 64))
    images = (np.random.default_rng(0).random((args.frames, 48, 64, 3)) * 255).astype(np.uint8)
    with torch.inference_mode():
        raw = backbone(torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255)
    if args.frames <= p:
        raise SystemExit(f"--frames must exceed --dim (the PCA is fitted on the frames' Gist), got {args.frames}")
    pca = PCA(n_components=p, variance_fraction=None).fit(raw.double()).float()
    reference = torch.randn(n, p, generator=g).cumsum(0) * 0.1 + torch.randn(n, p, generator=g)
    bank = HeadBank([Scale(size=s, offsets=4) for s in SIZES], in_dim=p)
    with torch.no_grad():
        bank.L.add_(0.05 * torch.randn(bank.L.shape, generator=g))
    matcher = SequenceMatcher()
    loc = Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference,
                    verifier=CoarseToFine(matcher=matcher), warmup_frames=20, device=dev)

    # Stream: the first S_max frames fill the state; time the frames after.
    warm = max(SIZES)
    feats, match_t, total_t = [], [], []
    for i in range(warm + args.frames):
        image = images[i % args.frames]
        _sync(dev)
        t0 = time.perf_counter()
        x = loc.features(image)
        _sync(dev)
        t1 = time.perf_counter()
        loc.step_features(x)
        _sync(dev)
        t2 = time.perf_counter()
        feats.append(t1 - t0)
        match_t.append(t2 - t1)
        total_t.append(t2 - t0)
    f_ms = statistics.median(feats[warm:]) * 1e3
    m_ms = statistics.median(match_t[warm:]) * 1e3
    t_ms = statistics.median(total_t[warm:]) * 1e3
    p95 = float(np.percentile(np.array(total_t[warm:]) * 1e3, 95))
    s_ms = s_p95 = None
    if args.speed_search:  # the same frames under the speed hypotheses (features excluded)
        searched = Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference,
                             verifier=CoarseToFine(matcher=matcher), warmup_frames=20, device=dev,
                             speed_search=SpeedSearch())
        xs = [loc.features(images[i % args.frames]) for i in range(args.frames)]
        reach = searched.history  # the slowest hypothesis's longest window fills the state
        timed = []
        for i in range(reach + args.frames):
            _sync(dev)
            t0 = time.perf_counter()
            searched.step_features(xs[i % args.frames])
            _sync(dev)
            timed.append(time.perf_counter() - t0)
        s_ms = statistics.median(timed[reach:]) * 1e3
        s_p95 = float(np.percentile(np.array(timed[reach:]) * 1e3, 95))

    # Batch: the default MultiScale over a whole query at equal speed, and with speed search.
    q = args.n
    query = reference + 0.5 * torch.randn(n, p, generator=g)
    frames = np.zeros((n, 1, 1, 3), np.uint8)
    pair = RoutePair("bench", Route("ref", frames), Route("qry", frames), torch.eye(n, dtype=torch.bool))
    ms = MultiScale(verifier=CoarseToFine)

    def batch(speed_search):
        inputs = build_inputs(pair, reference, query, bank, matcher, dev, centring="causal",
                              centring_warmup_frames=20, speed_search=speed_search)
        _sync(dev)
        t0 = time.perf_counter()
        ms.run("multi_scale", inputs)
        _sync(dev)
        return time.perf_counter() - t0

    b_equal = min(batch(None) for _ in range(2))
    b_speed = batch(SpeedSearch()) if args.speed_search else None
    print(f"python benchmarks/bench_localise.py {' '.join(sys.argv[1:])}  (torch {torch.__version__}, "
          f"python {platform.python_version()}, {platform.platform()})")
    print(f"streaming Localiser, reference {n} frames, 20 heads (sizes {SIZES} x 4 offsets), P={p}, "
          f"Gist 48x64, {args.threads} threads on {dev} ({platform.processor() or platform.machine()}):")
    print(f"  per frame: {t_ms:.1f} ms median (p95 {p95:.1f} ms) = features {f_ms:.1f} ms + matching and "
          f"verification {m_ms:.1f} ms")
    print(f"  batch, whole query of {q} frames at equal speed: {b_equal:.2f} s = {b_equal / q * 1e3:.2f} ms per "
          f"frame (features not included) -> streaming matching costs {m_ms / (b_equal / q * 1e3):.1f}x the "
          f"batch per frame")
    if b_speed is not None:
        print(f"  streaming with speed search ({len(SpeedSearch().speeds)} hypotheses + {len(SpeedSearch().refine_factors)} "
              f"along the profile): matching and verification {s_ms:.1f} ms per frame median (p95 {s_p95:.1f} ms), "
              f"{s_ms / m_ms:.1f}x equal speed's")
        print(f"  batch with speed search: {b_speed:.2f} s = {b_speed / q * 1e3:.2f} ms per frame")
    print(f"  target: at most 20 ms per frame with features -> {'met' if t_ms <= 20 else 'NOT met'}")


if __name__ == "__main__":
    main()
