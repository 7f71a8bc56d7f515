"""Methods: built from conf/methods, run on shared inputs, named once, oracle choices resolved."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from mspr_torch.data.synthetic import load_synthetic
from mspr_torch.eval.suite import evaluate_run
from mspr_torch.heads import HeadBank
from mspr_torch.matching import SequenceMatcher
from mspr_torch.methods import (
    Method,
    MethodOutput,
    MethodResult,
    MultiScale,
    OracleChoice,
    SingleScales,
    build_inputs,
    run_methods,
)
from mspr_torch.paths import PROJECT_ROOT
from mspr_torch.scales import Scale
from mspr_torch.verification import CoarseToFine

HEADLINE = ["multi_scale", "multi_scale_paper", "multi_scale_euclidean", "single_scale",
            "nearest_neighbour", "nearest_neighbour_learned", "nearest_neighbour_spearman", "seqslam",
            "svm_multi_scale", "svm_single_scale"]


def compose_train(*overrides: str):
    with initialize_config_dir(config_dir=str(PROJECT_ROOT / "conf"), version_base="1.3"):
        return compose(config_name="train", overrides=list(overrides))


@pytest.fixture(scope="module")
def inputs():
    """A small real pair (positions, so frames are resampled by distance) with noisy features."""
    pair = load_synthetic(n_frames=120, image_size=(32, 48), seed=3)
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(len(pair.reference), 8, generator=g)
    # the query sees the reference frame nearest in distance, plus noise
    d_ref = torch.as_tensor(pair.reference.distance_along_m())
    d_qry = torch.as_tensor(pair.query.distance_along_m())
    nearest = (d_qry[:, None] - d_ref[None]).abs().argmin(1)
    qry = ref[nearest] + 0.3 * torch.randn(len(pair.query), 8, generator=g)
    bank = HeadBank([Scale(size=4, offsets=2), Scale(size=8, offsets=2)], in_dim=8)
    return build_inputs(pair, ref, qry, bank, SequenceMatcher(top_k=5), torch.device("cpu"))


def test_config_builds_every_method_in_table_order():
    cfg = compose_train()
    methods = {k: instantiate(v) for k, v in cfg.methods.items()}
    assert list(methods) == HEADLINE
    assert all(isinstance(m, Method) for m in methods.values())
    # the papers' verifier is conf/verification/paper.yaml whatever verification= says
    cfg = compose_train("verification=coherence")
    ms = instantiate(cfg.methods.multi_scale).build_verifier(SequenceMatcher())
    paper = instantiate(cfg.methods.multi_scale_paper).build_verifier(SequenceMatcher())
    assert (ms.mode, paper.mode) == ("coherence", "paper")
    assert type(paper.hierarchy).__name__ == "FullHierarchy"


def test_dropping_baselines_leaves_seqslam_out(inputs):
    cfg = compose_train("~baselines")
    seqslam = instantiate(cfg.methods.seqslam)
    assert seqslam.run("seqslam", inputs).results == ()
    with pytest.raises(TypeError, match="SeqSLAM"):
        type(seqslam)(seqslam="seqslam")


def test_multi_scale_uses_the_matcher_without_speed_search(inputs):
    matcher = SequenceMatcher(speeds=[0.9, 1.0, 1.1], zscore_rows=True, top_k=3)
    same = matcher.equal_speed()
    assert same is not matcher and same.speeds is None and matcher.speeds == [0.9, 1.0, 1.1]
    assert (same.zscore_rows, same.top_k, same.anchor) == (True, 3, "end")
    assert SequenceMatcher().equal_speed().speeds is None
    method = MultiScale(verifier=CoarseToFine)
    assert method.build_verifier(matcher).matcher.speeds is None


def test_run_and_evaluate(inputs):
    cfg = compose_train()
    methods = {k: instantiate(v) for k, v in cfg.methods.items() if k != "seqslam"}
    run = run_methods(methods, inputs)
    assert run.index_space == "distance steps"
    assert [f"single_scale_s{s}" for s in (4, 8)] == [k for k in run.results if k.startswith("single_scale_s")]
    assert run.results["single_scale"].match is run.results["single_scale_s4"].match
    assert run.results["multi_scale"].extra == {"mode": "fused"}
    assert run.results["multi_scale_paper"].extra == {"mode": "paper"}
    assert run.results["nearest_neighbour_learned"].extra == {"head": "s4_o1"}
    plots = run.results["multi_scale"].plots
    assert plots is not None and plots.space == "distance steps" and set(plots.per_scale_index) == {"s4", "s8"}
    n_q = len(inputs.pair.query)
    for r in run.results.values():  # every answer is over the original query frames
        assert r.match.index.shape == (n_q,)
    scored = evaluate_run(run, inputs.pair)
    best = scored.methods["single_scale_best"]
    aucs = {k: scored.methods[k].metrics.auc for k in ("single_scale_s4", "single_scale_s8")}
    assert best.oracle_of == max(aucs, key=aucs.get) and best.metrics.auc == max(aucs.values())
    assert scored.headline() == ["multi_scale", "multi_scale_paper", "multi_scale_euclidean",
                                 "single_scale", "single_scale_best", "nearest_neighbour",
                                 "nearest_neighbour_learned", "nearest_neighbour_spearman",
                                 "svm_multi_scale", "svm_single_scale"]
    rows = list(scored.table_rows())  # non-headline rows follow the headline ones
    assert rows.index("single_scale_s8") == rows.index("single_scale_s4") + 1 > len(scored.headline())
    assert scored.table_rows()["single_scale_best"]["window_length"] == int(best.oracle_of[-1])


class _Constant(Method):
    """Answers reference frame 0 everywhere (a method added without touching the pipeline)."""

    def __init__(self, *, names=("constant",)):
        self.names = names

    def run(self, name, inputs):
        from mspr_torch.match import Match

        n = len(inputs.pair.query)
        match = Match(torch.zeros(n, dtype=torch.long), torch.ones(n, dtype=torch.float64))
        return MethodOutput(tuple(MethodResult(k, match) for k in self.names))


def test_a_new_method_is_one_object_and_names_are_unique(inputs):
    run = run_methods({"single_scale": SingleScales(), "constant": _Constant()}, inputs)
    assert "constant" in run.results
    scored = evaluate_run(run, inputs.pair)
    assert 0.0 <= scored.methods["constant"].metrics.recall_at_1 < 0.1
    with pytest.raises(ValueError, match="already has"):
        run_methods({"single_scale": SingleScales(), "other": _Constant(names=("single_scale",))}, inputs)
    with pytest.raises(TypeError, match="must build a Method"):
        run_methods({"x": object()}, inputs)


def test_oracle_choice_must_name_existing_results(inputs):
    class Bad(Method):
        def run(self, name, inputs):
            return MethodOutput((), (OracleChoice("best", ("missing",)),))

    with pytest.raises(ValueError, match="unknown results"):
        run_methods({"bad": Bad()}, inputs)


def test_no_scale_fits(inputs):
    bank = HeadBank([Scale(size=1000, offsets=1)], in_dim=8)
    with pytest.raises(ValueError, match="longer than the traverses"):
        build_inputs(inputs.pair, inputs.reference, inputs.query, bank, SequenceMatcher(), torch.device("cpu"))
