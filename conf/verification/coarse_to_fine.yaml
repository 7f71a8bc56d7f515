# Default: fine search within the coarse ranges widened by fine_margin frames; decision and
# confidence from the length-weighted mean of per-window z-scored costs of all scales.
_target_: mspr_torch.verification.CoarseToFine
mode: fused
fine_margin: 2
restrict: true
scale_weights: length         # equal | sqrt_length | length
