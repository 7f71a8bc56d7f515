# python categorise.py dataset.data_dir=/path/to/classes [features=houp] [classifier.C=1]
# Place categorisation (Fazl-Ersi & Tsotsos 2012): features of every image, the feature
# config's reduction (features.pca) fitted on the training images, a linear SVM.
defaults:
  - dataset: categories
  - features: houp
  - _self_

paths:
  data_dir: ${mspr_data_root:}
  output_dir: ${hydra:runtime.output_dir}
  cache_dir: ${oc.env:MSPR_CACHE_DIR,${mspr_project_root:}/.cache/features}

# LIBSVM with a linear kernel, as the paper (scikit-learn's SVC wraps LIBSVM; one-vs-one)
classifier:
  _target_: sklearn.svm.SVC
  kernel: linear
  C: 1.0

plots: true           # plots/confusion_matrix.png
seed: 0
device: auto          # auto | cpu | cuda | cuda:1 ...
cpu_matmul: ${oc.env:MSPR_CPU_MATMUL,auto}  # large CPU matrix products: auto (the faster of torch's MKL and NumPy's OpenBLAS, timed once) | torch | numpy
task_name: categorise

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
