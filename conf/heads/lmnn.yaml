# One LMNN Mahalanobis head per (scale, offset) tiling, all trained together by
# mspr_torch.training.train_heads(ref_features, tilings, out_dim=..., loss=instantiate(loss),
# optimizer=instantiate(optimizer), batch_size=..., val_every=..., val_knn_k=...,
# patience=..., trainer=cfg.trainer, ...).
out_dim: null          # null: square L (E = P); an int E < P: low-rank heads
loss:
  _target_: mspr_torch.heads.LMNNLoss
  k_targets: 3         # target neighbours: nearest same-field frames in the input space
  margin: 1.0          # hinge margin, squared-distance units of the (PCA) features
  push_weight: 0.5     # mu: pull weighted (1 - mu), push mu (Weinberger et al. 2005)
  max_chunk_elements: 16777216   # size of one (H, anchors, N) block of the impostor search
optimizer:
  _target_: torch.optim.Adam
  _partial_: true      # params come from the head bank
  lr: 0.01
batch_size: 1024       # anchor frames per step, each against all training frames; null: full batch
val_every: 5           # every 5th reference frame held out (20 %) for early stopping
val_knn_k: 1           # validation: k-NN place-field accuracy of held-out frames
patience: 5            # epochs without val/knn_acc improvement before stopping
min_delta: 0.0
