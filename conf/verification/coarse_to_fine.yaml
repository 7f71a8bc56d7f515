# Default: fine search within the coarse ranges widened by fine_margin frames; decision and
# confidence from the length-weighted mean of per-window z-scored costs of all scales.
# partial: windows near the start of the query (no room for the longest windows) are
# verified with the coarser scales that fit, so every frame from S_1 - 1 on gets an answer.
_target_: mspr_torch.verification.CoarseToFine
mode: fused
fine_margin: 2
restrict: true
scale_weights: length         # equal | sqrt_length | length
partial: true                 # false: answer only where every scale's window fits
partial_confidence: absent_zero  # absent scales count as z = 0 | mean | stouffer | group_zscore
confidence: fused             # fused | agreement (times the fraction of agreeing coarse scales)
