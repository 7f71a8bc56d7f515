# Chen et al., ICRA 2014 as written: every other segment's frames are negatives, a
# query segment's frames consolidated into one vector of scores, disjoint query
# segments. Scales keep the 1:2:3 ratio of the paper's 200, 400, 600 m.
defaults:
  - default
  - _self_
negatives: all
c_grid: [1, 10, 100]      # the wider C grid (C=100 wins on the synthetic route's finest scale)
score: positive           # non-firing SVMs (negative decision value) count 0, firing ones their value
aggregation: mean
query_segments: disjoint
finest: copy              # a coarse segment supports every fine segment it covers with its score
