"""The study's rows: per setting and method, its metrics with intervals and its tests.

:func:`aggregate_study` resamples every run once with the same bootstrap indices and
compares each setting with the baseline (the single smallest scale), on the same
query frames and seeds; settings that could not run keep a row saying why.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from mspr_torch.studies.grid import StudySetting
from mspr_torch.studies.outcomes import QueryOutcomes
from mspr_torch.studies.statistics import (
    MetricSamples,
    bootstrap_indices,
    mcnemar_test,
    paired_bootstrap_test,
    percentile_interval,
    resample_metrics,
)
from mspr_torch.studies.table import StudyRow

#: Per setting (keyed by its sizes): per seed, per method its outcomes; or why it was skipped.
StudyResults = Mapping[tuple[float, ...], "Mapping[int, Mapping[str, QueryOutcomes]] | str"]


def aggregate_study(
    settings: Sequence[StudySetting],
    results: StudyResults,
    *,
    methods: Sequence[str],
    baseline_sizes: tuple[float, ...],
    baseline_method: str = "single_scale",
    n_resamples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> list[StudyRow]:
    """Rows of the study table: per setting and method, intervals and tests against the baseline.

    Args:
        settings: the grid (:func:`study_settings`).
        results: per setting's sizes, per seed, per method its QueryOutcomes; or a string
            saying why the setting was skipped (e.g. :func:`infeasible_reason`).
        methods: methods to report, e.g. ``("multi_scale", "multi_scale_paper", "single_scale")``.
        baseline_sizes: sizes of the baseline run (the count-1 setting: the smallest scale).
        baseline_method: its method (``single_scale``: Algorithm 1 at the smallest scale).
        n_resamples: B bootstrap resamples of the query frames.
        level: interval coverage.
        seed: bootstrap generator seed.

    Returns:
        ``len(settings) * len(methods)`` rows in grid order.
    """
    ran = {k: v for k, v in results.items() if not isinstance(v, str)}
    n_q = _common_n_queries(ran)
    indices = bootstrap_indices(n_q, n_resamples, seed) if n_q else None
    cache: dict[tuple[tuple[float, ...], str], MetricSamples] = {}

    def samples(sizes: tuple[float, ...], method: str) -> MetricSamples:
        if (sizes, method) not in cache:
            per_seed = ran[sizes]
            cache[sizes, method] = resample_metrics(
                [per_seed[s][method] for s in sorted(per_seed)], indices
            )
        return cache[sizes, method]

    base = ran.get(tuple(baseline_sizes))
    base_seeds = None if base is None else sorted(base)
    rows = []
    for st in settings:
        res = results.get(st.sizes)
        for method in methods:
            head = dict(
                count=st.count, ratio=st.ratio, ratio_k=st.ratio_k, sizes=st.sizes, method=method
            )
            if res is None:
                rows.append(StudyRow(**head, status="n/a (not run)"))
                continue
            if isinstance(res, str):
                rows.append(StudyRow(**head, status=res))
                continue
            seeds = sorted(res)
            missing = [s for s in seeds if method not in res[s]]
            if missing:
                raise ValueError(f"setting {st.sizes}: no {method!r} outcomes for seeds {missing}")
            ms = samples(st.sizes, method)
            r100, area = (
                percentile_interval(ms.r100p, ms.r100p_samples, level),
                percentile_interval(ms.auc, ms.auc_samples, level),
            )
            tests = {}
            is_base = st.sizes == tuple(baseline_sizes) and method == baseline_method
            if base is not None and not is_base:
                if seeds != base_seeds:
                    raise ValueError(
                        f"setting {st.sizes} ran seeds {seeds} but the baseline ran {base_seeds}; "
                        f"the paired test needs the same seeds"
                    )
                bs = samples(tuple(baseline_sizes), baseline_method)
                t_r = paired_bootstrap_test(ms.r100p - bs.r100p, ms.r100p_samples, bs.r100p_samples)
                t_a = paired_bootstrap_test(ms.auc - bs.auc, ms.auc_samples, bs.auc_samples)
                tests = dict(
                    p_r100p=t_r.p_one_sided,
                    p_auc=t_a.p_one_sided,
                    p_r100p_two_sided=t_r.p_two_sided,
                    p_auc_two_sided=t_a.p_two_sided,
                )
                if len(seeds) == 1:
                    s = seeds[0]
                    tests["p_mcnemar_r1"] = mcnemar_test(
                        res[s][method].correct, base[s][baseline_method].correct
                    ).p_value
            sd = len(seeds) > 1
            rows.append(
                StudyRow(
                    **head,
                    status="ok",
                    r100p=r100.value,
                    r100p_lo=r100.lo,
                    r100p_hi=r100.hi,
                    auc=area.value,
                    auc_lo=area.lo,
                    auc_hi=area.hi,
                    r1=ms.r1,
                    n_queries=n_q,
                    n_seeds=len(seeds),
                    r100p_sd_seeds=float(np.std(ms.r100p_seeds, ddof=1)) if sd else math.nan,
                    auc_sd_seeds=float(np.std(ms.auc_seeds, ddof=1)) if sd else math.nan,
                    **tests,
                )
            )
    return rows


def _common_n_queries(ran: Mapping) -> int:
    sizes = {
        o.n_queries
        for per_seed in ran.values()
        for per_method in per_seed.values()
        for o in per_method.values()
    }
    if len(sizes) > 1:
        raise ValueError(f"runs of one study must share the query frames, got Q = {sorted(sizes)}")
    return sizes.pop() if sizes else 0
