# No learning: every head is the Euclidean metric on the PCA features (`heads=none`).
# The run still writes a checkpoint (identity heads plus the PCA), so eval.py works as
# after training; `multi_scale` then equals `multi_scale_euclidean`.
_target_: mspr_torch.training.HeadTraining
learn: false
out_dim: null
