"""The built-in demo route: a procedural street traversed twice (``dataset=synthetic``).

A stand-in, generated from a seed with no download, for the driving datasets of Chen,
Jacobson, Milford et al. (QUT 2014-2016), with the two properties their method is built
around: consecutive frames overlap smoothly (appearance is a continuous function of
position, so sequences of frames are meaningful) and the route is perceptually aliased
(look-alike stretches recur, so a single frame is ambiguous while a long enough window
is not).

One module per part: :mod:`~mspr_torch.data.synthetic.world` lays out the street
(blocks, repeated motifs, path); :mod:`~mspr_torch.data.synthetic.textures` paints its
layers; :mod:`~mspr_torch.data.synthetic.camera` projects them through a pinhole camera;
:mod:`~mspr_torch.data.synthetic.conditions` holds the day and dusk light;
:mod:`~mspr_torch.data.synthetic.loader` drives the two traverses and builds the
:class:`~mspr_torch.data.route.RoutePair`. What the default pair measures (how hard it
is for single frames and for sequences, how long it takes): ``docs/design.md``.
"""

from mspr_torch.data.synthetic.loader import load_synthetic

__all__ = ["load_synthetic"]
