# The default heads: LMNN trained for appearance change (see docs/design.md, "Heads").
# One Mahalanobis head per (scale, offset) tiling, all together; instantiate(cfg.heads)
# builds one mspr_torch.training.HeadTraining. The papers' setting is heads=paper, no
# learning heads=none.
#  - every reference frame is also rendered under `augment.views` random conditions
#    (light, contrast, blur, noise, night, haze, small shifts); dataset.train_traverses
#    adds real traverses of the route under other conditions;
#  - anchors are the frames of every view, targets and impostors the original reference
#    frames: a frame seen under another condition must find its own place field;
#  - validation is the same task on the held-out 20 % (their other views against the
#    training frames), and picks per head how far to shrink back toward Euclidean.
_target_: mspr_torch.training.HeadTraining
out_dim: null          # null: square L (E = P); an int E < P: low-rank heads
augment:
  _target_: mspr_torch.data.augment.ConditionAugment
  views: 2             # renderings per reference frame (features cached like the frames')
  seed: 0
  strength: 1.0        # 0..1, scales every change below toward none
  probability: 0.5     # chance of each photometric change per (view, frame)
loss:
  _target_: mspr_torch.heads.LMNNLoss
  k_targets: 3         # target neighbours: nearest original frames of the same field
  margin: 1.0
  push_weight: 0.5
  max_chunk_elements: 16777216
  max_candidates: 32   # impostors kept per (head, frame): the K nearest original frames of other fields
  candidate_slack: 0.5 # unused by the nearest search
  search: nearest      # one topk per block (logged: train/candidate_overflow)
refresh:
  _target_: mspr_torch.training.RefreshSchedule
  every: 1             # epochs between impostor searches
  tolerance: null
  max_every: 8
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.01
batch_size: 512
val_every: 5           # every 5th reference frame held out (20 %), with its views
val_knn_k: 1
shrinkage: [0.0, 0.25, 0.5, 0.75, 1.0]   # per head, chosen on validation; 0 is Euclidean
patience: 2            # epochs without a val/knn_acc gain of at least min_delta before stopping:
min_delta: 0.002       # 11 -> 7 epochs on the demo route, the heads table within 0.006 (README)
shrinkage_by: head     # head | scale (offsets of a scale share one) | all
shrinkage_rule: best   # best | one_se (the smallest alpha within one standard error of the best)
single_frame_rule: one_se   # the same choice for single-frame matching on a head (nearest_neighbour_learned)
anchor_views: all      # all | other (only the views' frames are anchors)
use_training_traverses: true    # dataset.train_traverses: more traverses of the route, as views
