# The methods every run compares, in table order. Each entry builds one method object
# (mspr_torch/methods/); its key is the method's name in metrics.json and the tables.
# Add a method: one module in mspr_torch/methods/ and one entry here. Drop one from a
# run: `~methods.seqslam`.
defaults:
  - _self_  # first, so the table keeps the order below
  # The papers' verifier is conf/verification/paper.yaml, whatever `verification=` says.
  - /verification@multi_scale_paper.verifier: paper

multi_scale:
  _target_: mspr_torch.methods.MultiScale
  verifier: ${verification}           # the run's verification (verification=...)
  embeddings: learned
  cost_matrix_max_elements: 25000000  # keep the smallest scale's cost matrix for plots up to this size
multi_scale_paper:
  _target_: mspr_torch.methods.MultiScale
  embeddings: learned
multi_scale_euclidean:
  _target_: mspr_torch.methods.MultiScale
  verifier: ${verification}
  embeddings: euclidean
single_scale:
  _target_: mspr_torch.methods.SingleScales
  embeddings: learned
nearest_neighbour:
  _target_: mspr_torch.methods.NearestNeighbour
  k: 5
nearest_neighbour_learned:
  _target_: mspr_torch.methods.NearestNeighbour
  head: finest
  k: 5
nearest_neighbour_spearman:          # HOUP's rule (Fazl-Ersi & Tsotsos 2012): 1 - Spearman rho on PCA features
  _target_: mspr_torch.methods.SpearmanNearestNeighbour
  k: 5
seqslam:
  _target_: mspr_torch.methods.SeqSLAMBaseline
  seqslam: ${oc.select:baselines,null}   # null (`~baselines`): SeqSLAM is left out
svm_multi_scale:                     # SVM arrays per scale, coherent on the finest (conf/svm)
  _target_: mspr_torch.methods.SVMArrays
  settings: ${svm}
  speed_search: false                # true: the speed hypotheses of speed_search too (docs/svm.md)
svm_single_scale:                    # the finest SVM array alone (the same trained array)
  _target_: mspr_torch.methods.SVMArrays
  settings: ${svm}
  max_scales: 1
  speed_search: false
