# python eval.py checkpoint=<run dir or heads.ckpt> [dataset=...]
# The checkpoint's own config supplies features, scales and heads; dataset, matching,
# verification and eval options come from here and the command line.
defaults:
  - train
  - _self_

checkpoint: ???
task_name: eval
