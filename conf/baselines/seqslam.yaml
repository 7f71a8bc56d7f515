# SeqSLAM baseline (Milford & Wyeth 2012) with OpenSeqSLAM's defaults.
_target_: mspr_torch.baselines.SeqSLAM
image_size: [32, 64]        # (height, width) after grayscale downsampling
patch_size: 8               # patch-normalisation side
ds: 10                      # trajectory length: ds + 1 query frames
v_min: 0.8                  # velocities searched: reference frames per query frame
v_max: 1.2
v_step: 0.1
contrast_window: 10         # local contrast enhancement along the reference axis
uniqueness_window: 10       # starts within window/2 of the best are not "second best"
window: centered            # centered (OpenSeqSLAM's code) | end (the paper)
confidence: uniqueness      # uniqueness (OpenSeqSLAM's ratio) | score (raw trajectory score)
top_k: 5                    # length of Match.ranked (null: none)
