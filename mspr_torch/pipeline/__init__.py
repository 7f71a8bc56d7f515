"""The pipeline: config in, trained heads, compared methods and exported results out.

The only package besides ``training/`` that knows Hydra: it turns ``conf/`` into the
objects of the other packages (``recipes``: ``train``/``evaluate``; ``stages``: one
step each; ``checkpoints``: run checkpoints and their saved config).
"""

from omegaconf import OmegaConf

from mspr_torch.paths import PROJECT_ROOT, data_root

for _name, _fn in (
    ("mspr_data_root", lambda: str(data_root())),
    ("mspr_project_root", lambda: str(PROJECT_ROOT)),
):
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)

from mspr_torch.pipeline.recipes import evaluate, train  # noqa: E402
from mspr_torch.pipeline.stages import (  # noqa: E402
    Features,
    compare_methods,
    compute_features,
    resolve_device,
)

__all__ = ["Features", "compare_methods", "compute_features", "evaluate", "resolve_device", "train"]
