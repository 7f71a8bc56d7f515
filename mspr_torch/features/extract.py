"""Batched feature extraction for a route, with an on-disk cache.

Like hloc's ``extract_features.main``, this stage skips work already done: the
features of a route are cached in one file keyed by the route's content
fingerprint, the backbone class and its ``config()``, the output dimension and
the cache format version. Files are written atomically
(:func:`mspr_torch.files.atomic_open`) and verified on load (header, key, size,
checksum, finite values); a stale or corrupt file is rebuilt with a logged warning
naming it. Several processes may fill one cache at once: each writes its own temporary
file and the last ``os.replace`` wins with a complete file.

Cache file layout: 8-byte magic ``MSPRFEAT``, little-endian uint32 header length,
a UTF-8 JSON header (format, key, shape, dtype, sha256 of the payload, and the key
data in clear for inspection), then N*D float32 values, row-major.
"""

from __future__ import annotations

import hashlib
import json
import logging
import struct
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mspr_torch.data.route import Route
from mspr_torch.features.base import Backbone, to_tensor
from mspr_torch.files import atomic_open

log = logging.getLogger(__name__)

CACHE_FORMAT_VERSION = 1
_MAGIC = b"MSPRFEAT"


class CacheError(ValueError):
    """A feature cache file is unreadable, truncated or for another key."""


def cache_key(route: Route, backbone: Backbone) -> tuple[str, dict]:
    """Key of a route's features under a backbone.

    Returns:
        (hex sha256 key, the JSON-able key data it was computed from).
    """
    cls = type(backbone)
    data = {
        "format": CACHE_FORMAT_VERSION,
        "route": route.fingerprint(),
        "n_frames": len(route),
        "backbone": f"{cls.__module__}.{cls.__qualname__}",
        "config": backbone.config(),
        "out_dim": int(backbone.out_dim),
    }
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest(), data


def cache_path(cache_dir: Path, route: Route, backbone: Backbone, key: str) -> Path:
    """File of a cache entry: ``<cache_dir>/<route>-<Backbone>-<key[:16]>.feat``."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in route.name)
    return Path(cache_dir) / f"{safe}-{type(backbone).__name__}-{key[:16]}.feat"


def extract_features(
    route: Route,
    backbone: Backbone,
    *,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    cache_dir: str | Path | None = None,
    num_workers: int = 0,
    progress: bool = True,
) -> torch.Tensor:
    """Features of every frame of a route.

    Frames are decoded (``route.image``), resized by ``backbone.prepare``, batched
    and run through ``backbone`` under ``torch.inference_mode`` on ``device``; the
    backbone is moved to ``device`` and put in eval mode. With ``num_workers`` > 0
    a thread pool decodes and resizes the next batch while the current one runs
    (OpenCV releases the GIL).

    Args:
        route: the traverse (N frames).
        backbone: feature extractor with ``out_dim`` D and ``config()``.
        batch_size: frames per forward pass.
        device: where ``forward`` runs.
        cache_dir: folder of the feature cache, or None for no cache.
        num_workers: decoding threads (0 = decode in the calling thread).
        progress: show a tqdm progress bar.

    Returns:
        (N, D) float32 features on the CPU.

    Raises:
        mspr_torch.data.images.ImageDecodeError: a frame does not decode (names the file).
        ValueError: bad arguments, the backbone returns another shape than (B, D), or NaN
            or inf for a frame (the frame, the route and the file named).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    path = key = key_data = None
    if cache_dir is not None:
        key, key_data = cache_key(route, backbone)
        path = cache_path(Path(cache_dir), route, backbone, key)
        if path.exists():
            try:
                feats = read_cache(path, key=key, shape=(len(route), int(backbone.out_dim)))
                log.info("features of %s from cache %s", route.name, path)
                return feats
            except CacheError as err:
                log.warning("rebuilding feature cache %s: %s", path, err)

    feats = _compute(route, backbone, batch_size, torch.device(device), num_workers, progress)
    if path is not None:
        write_cache(path, feats, key=key, key_data=key_data)
        log.info("features of %s cached in %s", route.name, path)
    return feats


def _compute(
    route: Route,
    backbone: Backbone,
    batch_size: int,
    device: torch.device,
    num_workers: int,
    progress: bool,
) -> torch.Tensor:
    n, d = len(route), int(backbone.out_dim)
    backbone.to(device).eval()
    out = torch.empty(n, d, dtype=torch.float32)
    starts = list(range(0, n, batch_size))

    def load(i: int) -> np.ndarray:
        return backbone.prepare(route.image(i))

    def load_batch(start: int, pool: ThreadPoolExecutor | None) -> np.ndarray:
        idx = range(start, min(start + batch_size, n))
        imgs = list(pool.map(load, idx)) if pool is not None else [load(i) for i in idx]
        return np.stack(imgs)  # [B,H,W,3]

    # One thread assembles the next batch while the current one runs; it farms the
    # frames out to the decode pool (separate, so it can never wait on itself).
    pool = ThreadPoolExecutor(num_workers) if num_workers > 0 else None
    ahead = ThreadPoolExecutor(1) if num_workers > 0 else None
    bar = tqdm(total=n, desc=f"features {route.name}", unit="frame", disable=not progress)
    try:
        pending = ahead.submit(load_batch, starts[0], pool) if ahead is not None else None
        for j, start in enumerate(starts):
            if ahead is not None:
                batch = pending.result()
                if j + 1 < len(starts):
                    pending = ahead.submit(load_batch, starts[j + 1], pool)
            else:
                batch = load_batch(start, None)
            x = to_tensor(batch).to(device)  # [B,H,W,3] uint8 -> [B,3,H,W] float
            with torch.inference_mode():
                y = backbone(x)
            if tuple(y.shape) != (len(batch), d):
                raise ValueError(
                    f"{type(backbone).__name__} returned {tuple(y.shape)} for a batch of "
                    f"{len(batch)}, expected ({len(batch)}, out_dim={d})"
                )
            _check_finite_rows(y, start, route, backbone)
            out[start : start + len(batch)] = y.float().cpu()
            bar.update(len(batch))
    finally:
        bar.close()
        if ahead is not None:
            ahead.shutdown(wait=True, cancel_futures=True)
            pool.shutdown(wait=True, cancel_futures=True)
    return out


def _check_finite_rows(y: torch.Tensor, start: int, route: Route, backbone: Backbone) -> None:
    """ValueError naming the first frame of a batch whose features hold NaN or inf.

    Checked here, where the frame (and its file) is known, rather than downstream in PCA
    or matching; such features are never cached.
    """
    rows = (~torch.isfinite(y)).any(dim=1)
    if not bool(rows.any()):
        return
    i = start + int(rows.nonzero()[0])
    frame = route.frames[i] if route.is_files else None
    where = "" if frame is None else f" ({frame})"
    raise ValueError(
        f"{type(backbone).__name__} returned NaN or inf features for frame {i} of route "
        f"{route.name!r}{where}; expected finite features"
    )


def write_cache(path: Path, feats: torch.Tensor, *, key: str, key_data: dict | None = None) -> None:
    """Write (N, D) features atomically (:func:`mspr_torch.files.atomic_open`)."""
    payload = np.ascontiguousarray(feats.detach().cpu().numpy().astype("<f4", copy=False))
    header = {
        "format": CACHE_FORMAT_VERSION,
        "key": key,
        "shape": list(payload.shape),
        "dtype": "<f4",
        "sha256": hashlib.sha256(payload.tobytes()).hexdigest(),
        "key_data": key_data,
    }
    head = json.dumps(header, sort_keys=True, default=str).encode()
    with atomic_open(path, "wb") as f:
        f.write(_MAGIC + struct.pack("<I", len(head)) + head)
        f.write(payload.tobytes())


def read_cache(path: Path, *, key: str, shape: tuple[int, int]) -> torch.Tensor:
    """Read and verify a cache file.

    Returns:
        (N, D) float32 CPU tensor.

    Raises:
        CacheError: unreadable, bad magic/header, another key or shape, wrong size, checksum
            mismatch, NaN or inf values.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as err:  # unreadable: rebuilt like a damaged file (the write names any failure)
        raise CacheError(f"{path}: unreadable ({err.strerror or err})") from None
    pre = len(_MAGIC) + 4
    if len(raw) < pre or raw[: len(_MAGIC)] != _MAGIC:
        raise CacheError(f"{path} is not a feature cache file (bad magic)")
    (hlen,) = struct.unpack("<I", raw[len(_MAGIC) : pre])
    try:
        header = json.loads(raw[pre : pre + hlen].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CacheError(f"{path}: unreadable header ({err})") from None
    if not isinstance(header, dict) or not isinstance(header.get("shape", []), list):
        raise CacheError(f"{path}: header is not a feature cache header (expected a JSON object)")
    if header.get("format") != CACHE_FORMAT_VERSION:
        raise CacheError(f"{path}: format {header.get('format')}, expected {CACHE_FORMAT_VERSION}")
    if header.get("key") != key:
        raise CacheError(f"{path}: key {str(header.get('key'))[:16]}..., expected {key[:16]}...")
    if tuple(header.get("shape", ())) != tuple(shape):
        raise CacheError(f"{path}: shape {header.get('shape')}, expected {list(shape)}")
    body = raw[pre + hlen :]
    expected = shape[0] * shape[1] * 4
    if len(body) != expected:
        raise CacheError(f"{path}: {len(body)} payload bytes, expected {expected} (truncated?)")
    if hashlib.sha256(body).hexdigest() != header.get("sha256"):
        raise CacheError(f"{path}: payload checksum mismatch (corrupt)")
    arr = np.frombuffer(body, dtype="<f4").reshape(shape)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():  # cached before extraction refused non-finite features
        raise CacheError(f"{path}: features hold NaN or inf (first at frame {int(np.argmax(bad))})")
    return torch.from_numpy(arr.astype(np.float32))  # copy: writable, native order
