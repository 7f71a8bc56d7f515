# Arrays of SVMs per scale with cross-scale coherence (Chen et al., ICRA 2014), as the
# methods svm_multi_scale / svm_single_scale run them. Measured defaults: docs/svm.md.
# The paper as written: svm=paper. Every key: mspr_torch/svm/settings.py.
_target_: mspr_torch.svm.SVMSettings
scales: [10, 20, 30]      # segment length per scale, finest first (1:2:3 like 200, 400, 600 m)
unit: frames              # frames | metres (metres: distance steps of the sequence index space)
negatives: adjacent       # all (2014: every other segment) | adjacent (the review: N nearest)
n_adjacent: 9             # N
c_grid: [1, 10]           # soft margin C tried by cross-validation on the reference (100 never won)
gamma_grid: [0.25, 1, 4]  # RBF width tried, x 1/(P var(features)) (scikit-learn's "scale")
cv_folds: 3               # blocked folds: consecutive blocks of every segment
score: relative           # relative (fires within one margin of the frame's best SVM) | positive (paper) | decision | probability
aggregation: aligned      # aligned (window frames read by the SVMs of their aligned reference frames) | mean (paper: one vector per segment)
query_segments: disjoint  # disjoint (paper: consecutive query segments) | sliding (a window ending at every query frame)
finest: share             # Eq. 3: share (each scale sums to one on the finest segments) | copy (paper: a coarse score copied to each)
n_jobs: 1                 # joblib workers per array (loky processes; pays off on long routes only)
cache_size_mb: 200        # libsvm kernel cache per SVM
