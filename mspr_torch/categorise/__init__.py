"""Place categorisation (Fazl-Ersi & Tsotsos, IJRR 2012): which kind of place a frame shows.

A labelled image set (a folder per class, :mod:`~mspr_torch.categorise.data`), split per
class into training and test images; features from any backbone, reduced on the
training images; a linear SVM (:mod:`~mspr_torch.categorise.classify`); accuracy per
class, a confusion matrix (:mod:`~mspr_torch.categorise.report`) and its figure
(:mod:`~mspr_torch.categorise.plots`, imported only when drawn). ``categorise.py`` runs
it from ``conf/categorise.yaml``.
"""

from mspr_torch.categorise.classify import Categorisation, categorise
from mspr_torch.categorise.data import CategorySplit, LabelledImages, load_categories
from mspr_torch.categorise.recipe import run_categorisation
from mspr_torch.categorise.report import write_report

__all__ = [
    "Categorisation",
    "CategorySplit",
    "LabelledImages",
    "categorise",
    "load_categories",
    "run_categorisation",
    "write_report",
]
