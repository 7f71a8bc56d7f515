# Default: fine search within the coarse candidate ranges widened by fine_margin frames;
# decision and confidence from the length-weighted mean of per-window z-scored costs of
# all scales. Windows near the start of the query (no room for the longest windows) are
# verified with the coarser scales that fit, so every frame from S_1 - 1 on gets an answer.
# Measurements behind each choice: docs/design.md.
_target_: mspr_torch.verification.CoarseToFine
_partial_: true            # the matcher comes from conf/matching at run time
rule:
  _target_: mspr_torch.verification.FusedRule
  fine_margin: 2
  restrict: true            # search only the coarse candidate ranges (false: all starts)
  length_exponent: 1.0      # scale weights S^e: 0 equal, 0.5 sqrt S, 1 S
  position_frames: 0        # r > 0: windows of <= position_max_window frames re-pick the answer
  position_max_window: 24   # within r frames of the fused best (a long window at a slightly wrong speed misplaces its end)
hierarchy:
  _target_: mspr_torch.verification.PartialHierarchy
  confidence:
    # absent scales count as z = 0 | RenormalisedMean | StoufferZ | GroupZScore
    _target_: mspr_torch.verification.AbsentScalesAsZero
