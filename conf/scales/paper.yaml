# The geometric series of Chen et al. (2016, Table 1): smallest * ratio**k, k < count.
# The paper: smallest 6 frames, ratio 2^(1/4) ... 2^(5/4), up to 6 scales; in frames
# every size is rounded half up (ratio 2^(1/4): 6, 7, 8, 10, 12, 14).
# Override e.g. scales.scales.ratio=1.4142 scales.scales.count=6.
unit: frames
scales:
  _target_: mspr_torch.scales.make_scales
  unit: ${..unit}
  smallest: 6
  ratio: 2.0
  count: 6
  offsets: 4
