"""mspr_torch: multi-scale visual place recognition in PyTorch.

Follows Chen, Jacobson, Milford et al. (QUT, 2014-2016): frames become feature
vectors (pixels, Gist, convnet + PCA); the reference traverse is cut into place
fields at several scales with overlapping tilings; one LMNN Mahalanobis metric is
learned per scale and offset; query windows are matched as sequences and verified
coarse to fine.

Shape glossary, used in every docstring:

    B  batch                 N  frames            Q / R  query / reference frames
    C, H, W  image           D  feature dim       P  PCA dim
    E  embedding dim         S  scale length (frames)
    K  shortlist             M  offsets (tilings) per scale

Conventions: costs and distances everywhere, lower is better; matrices are
(queries, references) = (Q, R), the order of ``torch.cdist(query, ref)``.
"""

__version__ = "0.1.0"
