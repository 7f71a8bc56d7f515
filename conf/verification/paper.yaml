# Algorithm 2 / Eq. 9 as written: fine search in [P(S_c), P(S_c) + S_c - S_1], lowest fine
# cost wins; only query frames where every scale's window fits get an answer.
_target_: mspr_torch.verification.CoarseToFine
_partial_: true            # the matcher comes from conf/matching at run time
rule:
  _target_: mspr_torch.verification.PaperRule
  fine_margin: 0
hierarchy:
  _target_: mspr_torch.verification.FullHierarchy
