# Earlier papers' rule: keep the finest hypothesis only when every coarser scale's window
# overlaps it (within fine_margin frames); others get no answer (index -1, cost +inf).
# Where a coarser scale's window does not fit yet, only the scales that fit are checked.
_target_: mspr_torch.verification.CoarseToFine
_partial_: true            # the matcher comes from conf/matching at run time
rule:
  _target_: mspr_torch.verification.CoherenceRule
  fine_margin: 2
hierarchy:
  _target_: mspr_torch.verification.PartialHierarchy
