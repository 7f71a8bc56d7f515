# The pipeline's keyword arguments of lightning.Trainer, passed to
# mspr_torch.training.train_heads (callbacks, loggers and default_root_dir are added
# there; mspr_torch.pipeline.stages.trainer_kwargs sets accelerator and devices from `device`). This file is
# their one source: train_heads without them uses Lightning's own defaults plus
# mspr_torch.training.train.TRAINER_BASE (devices 1, deterministic).
accelerator: auto      # auto | cpu | gpu
devices: 1
max_epochs: 100        # early stopping on val/knn_acc usually ends sooner
precision: 32-true     # 32-true | 64-true | bf16-mixed (the LMNN hinge runs in float32 regardless)
deterministic: true
enable_progress_bar: true
log_every_n_steps: 1
num_sanity_val_steps: 0
