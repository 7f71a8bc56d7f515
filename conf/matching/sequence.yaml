# Single-scale sequence matching (Algorithm 1, Eq. 7-8); also the matcher CoarseToFine uses.
_target_: mspr_torch.matching.SequenceMatcher
stride: 1                     # 1 = one hypothesis per query frame; = S for consecutive clusters
anchor: end                   # end (online: window ends at the current frame) | center
zscore_rows: false            # z-score each query frame's distances over all references
local_contrast_window: null   # SeqSLAM local contrast (reference frames), e.g. 10; off by default
speeds: null                  # e.g. [0.8, 0.9, 1.0, 1.1, 1.25] (single-scale only)
chunk_rows: 256               # query rows per chunk (two work buffers of 4 heads x (256 + S) x R: 40 MB at R = 3,576)
top_k: 5                      # reference frames kept per query frame for recall@K
