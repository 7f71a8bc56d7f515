# Earlier papers' rule: keep the finest hypothesis only when every coarser scale's window overlaps it
# (within fine_margin frames); others get no answer (index -1, cost +inf).
# partial: where a coarser scale's window does not fit yet, only the scales that fit are checked.
_target_: mspr_torch.verification.CoarseToFine
mode: coherence
fine_margin: 2
partial: true
