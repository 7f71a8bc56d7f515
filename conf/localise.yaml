# python localise.py checkpoint=outputs/train/<run> source=<image folder or video file>
checkpoint: ???          # a train.py run directory (or its heads.ckpt)
source: ???              # image folder (natural name order) or video file (.mp4, .avi, ...)
out: ${hydra:runtime.output_dir}/answers.csv   # one row per frame, renamed from .partial at the end; null: none
device: auto             # auto | cpu | cuda | cuda:1 ...
cpu_matmul: ${oc.env:MSPR_CPU_MATMUL,auto}  # large CPU matrix products: auto (the faster of torch's MKL and NumPy's OpenBLAS, timed once) | torch | numpy
odometry: null           # CSV with header distance_m, one row per frame: match on the run's distance steps
speed_search: null       # without odometry: null as the run (auto: when the reference is long enough) | true | false
threshold: null          # confidence (cost) above which an answer is withheld; null: every answer stands
strict_frame_shape: true # refuse images of another size than the reference's (false: resize any)
print_every: 1           # print every n-th answer (0: none)
progress: true           # progress bar
live_plot: null          # PNG redrawn as answers come (e.g. live.png); null: off
live_plot_every: 25      # frames between redraws
task_name: localise

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
