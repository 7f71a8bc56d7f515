# Earlier papers' rule: keep the finest hypothesis only when every coarser scale's window overlaps it
# (within fine_margin frames); others get no answer (index -1, cost +inf).
_target_: mspr_torch.verification.CoarseToFine
mode: coherence
fine_margin: 2
