# The papers' setting (Chen et al. 2016, §3.3): LMNN on the reference traverse alone,
# 20 % of its frames held out for early stopping on within-traverse k-NN accuracy, the
# heads used as trained. `heads=paper`; the default (heads=lmnn) trains for appearance change.
# How the LMNN Mahalanobis heads are trained (one per (scale, offset) tiling, all
# together): instantiate(cfg.heads) builds one mspr_torch.training.HeadTraining, which
# mspr_torch.pipeline.train passes to mspr_torch.training.train_heads. A key HeadTraining (or a nested
# object) does not take fails when it is built; keys left out take its defaults.
_target_: mspr_torch.training.HeadTraining
out_dim: null          # null: square L (E = P); an int E < P: low-rank heads
loss:
  _target_: mspr_torch.heads.LMNNLoss
  k_targets: 3         # target neighbours: nearest same-field frames in the input space
  margin: 1.0          # hinge margin, squared-distance units of the (PCA) features
  push_weight: 0.5     # mu: pull weighted (1 - mu), push mu (Weinberger et al. 2005)
  max_chunk_elements: 16777216   # size of one (H, anchors, N) block of the impostor search
  # Active set (Weinberger & Saul 2009): impostors within (1 + slack)(max_j d(i,j) + margin),
  # searched densely on the current metric as `refresh` says; steps use only these.
  # Exact while no active impostor is missed (logged: train/impostors_missed*). null: dense every step.
  max_candidates: 64   # cap K per (head, frame); steps cost what the rows hold (-1 padding is dropped)
  candidate_slack: 0.5 # relative extra radius (covers distances scaling by up to sqrt(1.5) between searches)
refresh:
  _target_: mspr_torch.training.RefreshSchedule
  every: 1             # epochs between dense searches (the first interval when tolerance is set)
  tolerance: 0.001     # adapt: double the interval while the replaced set missed <= 0.1 % of active
                       # terms, halve it otherwise (logged: train/refresh_every); null: fixed interval
  max_every: 8         # longest adapted interval, epochs
optimizer:
  _target_: torch.optim.Adam
  _partial_: true      # params come from the head bank
  lr: 0.01
batch_size: 256        # anchor frames per step (several steps per epoch even on short routes); null: full batch
val_every: 5           # every 5th reference frame held out (20 %) for early stopping
val_knn_k: 1           # validation: k-NN place-field accuracy of held-out frames
patience: 5            # epochs without val/knn_acc improvement before stopping
min_delta: 0.0
use_training_traverses: false   # the papers train on the reference traverse alone
