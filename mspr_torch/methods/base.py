"""The interface of a compared method: inputs in, named results out.

A method is a small object built from its ``conf/methods`` entry (a ``_target_``
node); the entry's key is the method's name, so names are unique by construction
and :func:`~mspr_torch.methods.suite.run_methods` refuses two results with one name.
Adding a method is one module in this package plus one entry in the config.
"""

from __future__ import annotations

from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput


class Method:
    """A compared method. Subclasses implement :meth:`run`."""

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        """Match the query traverse.

        Args:
            name: the method's name (its ``conf/methods`` key); results are named
                after it.
            inputs: the features, heads and matcher shared by every method.

        Returns:
            The method's results (matches over the original query frames, on CPU).
        """
        raise NotImplementedError
