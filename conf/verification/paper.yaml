# Algorithm 2 / Eq. 9 as written: fine search in [P(S_c), P(S_c) + S_c - S_1], lowest fine cost wins;
# only query frames where every scale's window fits get an answer (partial: false).
_target_: mspr_torch.verification.CoarseToFine
mode: paper
fine_margin: 0
partial: false
