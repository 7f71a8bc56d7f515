# python train.py [group=option ...] [key=value ...]
defaults:
  - dataset: synthetic
  - features: gist
  - scales: default
  - heads: lmnn
  - trainer: default
  - matching: sequence
  - verification: coarse_to_fine
  - methods: default
  - baselines: seqslam
  - svm: default          # the SVM arrays of svm_multi_scale / svm_single_scale (svm=paper: as published)
  - eval: default
  - _self_

paths:
  # Real datasets: $MSPR_DATA_DIR, else ../shared/data beside the project.
  data_dir: ${mspr_data_root:}
  output_dir: ${hydra:runtime.output_dir}
  # Feature cache shared across runs (keyed by route files + backbone config).
  cache_dir: ${oc.env:MSPR_CACHE_DIR,${mspr_project_root:}/.cache/features}

pipeline:
  # Subtract each traverse's mean feature before matching (normalises global appearance
  # change between traverses). causal: each query frame minus the running mean of the
  # frames up to it, what a robot has (default) | offline: minus the whole query's mean,
  # future frames included (marked in metrics.json) | none.
  center_per_traverse: causal
  # causal: the running mean starts at the reference's mean with this weight in frames.
  centring_warmup_frames: 20
  # Resample both traverses to uniform distance steps before sequence matching when
  # both carry odometry/positions: auto (median reference step), metres, or null (off).
  resample_step_m: auto

# Speed hypotheses of every sequence method (multi-scale and single-scale) when the
# query's speed relative to the reference is unknown: the query is matched under each
# constant speed, all scales alike, and each frame keeps the most confident one.
speed_search:
  _target_: mspr_torch.matching.SpeedSearch
  min_speed: 0.5      # reference frames per query frame
  max_speed: 2.0
  count: 17           # geometric grid (ratio 2^(1/8) here); 1.0 is always included
  when: auto          # auto: only when frames are matched as they are (no distance) | always | never
  smoothing_frames: 1 # causal mean of costs over this many frames picks each frame's speed
  profile_frames: 144 # refine: the grid's speeds -> a running-median profile over this many frames; match along it (0: off)
  refine_factors: [0.96, 0.98, 1.02, 1.04]   # relative speeds around the grid's profile, with 1 (2 % steps: it is 1.5-2 % off at constant speeds)
  min_windows: 4      # auto: only when min_speed x query frames >= this x the longest window
  shared_distances_gb: 2.0  # hypotheses share each head's distance matrix when all fit (0: never)
  # Multi-scale methods: hold the query still along the profile on frames that repeat the
  # previous one (squared PCA distance <= this x the running median of moving frames'), where
  # the reference keeps moving at the place reached. 0: off.
  stationary_ratio: 0.02
  stationary_window: 200   # moving frames of that running median
  # Multi-scale methods: each frame's best grid answer competes with the answers along the
  # profile (the most confident stays). Paid on nordland_dev with a 48-frame profile, not
  # with 144; hurts on the tests' synthetic walk (README "Speed"); false: the profile's alone.
  keep_grid: false
  # Multi-scale methods: where the profile's largest and smallest speeds over the last
  # changing_frames differ by more than this ratio (the speed is changing, and a running
  # median lags it), each frame's best grid answer competes with the profile's. null: off.
  changing_ratio: 1.10
  changing_frames: 150
  # ... and there sequence verification uses only the windows of at most this many frames
  # (a window follows one straight line; a long one cannot follow a changing speed). null: all.
  changing_max_frames: 48
  # ... and the speed is changing too where the running median of the last this many frames'
  # speed estimates departs from the profile by more than changing_ratio (the 144-frame
  # median lags a speed that keeps changing). null: off.
  changing_lag_frames: null
  # Multi-scale methods: the speed profile from a causal monotone alignment of the finest
  # scale's frames (alignment), or from each frame's best grid speed (grid, as above).
  profile: grid
  alignment:
    step_penalty: 0.3     # cost (z-scored distance) per frame a step differs from one
    restart_penalty: 10.0 # cost of starting a new path
    max_step: 3           # the most reference frames one query frame may advance
    fit_frames: 48        # frames of the traced-back path the speed is fitted on
    fit_degree: 2         # 2: slope of a quadratic at the newest frame (no lag); 1: a line
    refine_factors: [0.92, 0.96, 1.04, 1.08]   # around this profile (its slope errs by more)

# Method whose recall at 100 % precision train.py returns (the objective of sweeps).
objective: multi_scale

seed: 0
device: auto          # auto | cpu | cuda | cuda:1 ...
cpu_matmul: ${oc.env:MSPR_CPU_MATMUL,auto}  # large CPU matrix products: auto (the faster of torch's MKL and NumPy's OpenBLAS, timed once) | torch | numpy
init_from: null       # checkpoint to start the heads from (fine-tuning)
refit_pca: false      # with init_from: refit PCA on the new reference (heads need the same P)
task_name: train

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
