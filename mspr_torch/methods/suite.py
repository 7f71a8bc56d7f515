"""Run the configured methods on the same inputs and collect their results."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodResult, OracleChoice

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MethodRun:
    """Every result of one run, in the order the methods produced them.

    Attributes:
        results: per name its MethodResult.
        oracle_choices: results to pick after evaluation (e.g. ``single_scale_best``).
        index_space: "frames" or "distance steps" (of sequence matching).
    """

    results: dict[str, MethodResult]
    oracle_choices: tuple[OracleChoice, ...]
    index_space: str

    def first_with_plots(self) -> MethodResult | None:
        """The first result that carries sequence plot data, or None."""
        return next((r for r in self.results.values() if r.plots is not None), None)


def run_methods(methods: Mapping[str, Method], inputs: MethodInputs) -> MethodRun:
    """Run each method on ``inputs``.

    Args:
        methods: per name the method object (``conf/methods``), in table order.
        inputs: the shared inputs (:func:`~mspr_torch.methods.inputs.build_inputs`).

    Returns:
        The MethodRun.

    Raises:
        ValueError: two results with the same name, or an oracle choice naming a
            result that does not exist.
    """
    results: dict[str, MethodResult] = {}
    choices: list[OracleChoice] = []
    names: set[str] = set()
    with torch.inference_mode():
        for name, method in methods.items():
            if not isinstance(method, Method):
                raise TypeError(f"methods.{name} must build a Method, got {type(method).__name__}")
            log.info("method %s", name)
            out = method.run(name, inputs)
            for r in out.results:
                _claim(r.name, names, name)
                results[r.name] = r
            for c in out.oracle_choices:
                _claim(c.name, names, name)
                missing = [k for k in c.candidates if k not in results]
                if missing or not c.candidates:
                    raise ValueError(f"{name}: oracle choice {c.name!r} names unknown results {missing}")
                choices.append(c)
    return MethodRun(results, tuple(choices), inputs.index_space)


def _claim(result: str, names: set[str], method: str) -> None:
    if result in names:
        raise ValueError(f"method {method!r} gives a result named {result!r}, which another result already has")
    names.add(result)
