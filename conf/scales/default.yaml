# Place-field scales (Chen et al. 2016, §3.2): one record per scale, smallest first.
# unit: frames (sizes are frame counts, integers) | metres (sizes are metres along the
# route, fields cut by Route.distance_along_m()). Each scale has `offsets` tilings
# shifted by size * (m - 1) / offsets (Eq. 6); one head is learned per tiling.
# Build: scales = instantiate(cfg.scales.scales); tilings = build_tilings(scales,
# n_frames=R) for frames, build_tilings(scales, distance_m=route.distance_along_m()) for metres.
unit: frames
scales:
  _target_: mspr_torch.scales.scales_from_records
  unit: ${..unit}
  records:
    - {size: 6, offsets: 4}
    - {size: 12, offsets: 4}
    - {size: 24, offsets: 4}
    - {size: 48, offsets: 4}
    - {size: 96, offsets: 4}
