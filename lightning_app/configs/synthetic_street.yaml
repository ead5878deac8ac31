# OASIS-DC fine-tuning: generated KITTI-like street scenes (a simulation, no download), on the whole training split
# (1500 steps). The few-shot regimes (synthetic_street_1shot, synthetic_street_10shot, synthetic_street_100shot,
# synthetic_street_1seq) extend this file: the same model, loss, optimiser and batch; only the subset and the step
# budget change.
seed_everything: 0
model:
  d_max: 80.0
  lr: 0.005                        # the benchmark recipe (lightning_app/recipe.py, docs/training.md)
  weight_decay: 0.0001
  w_l1l2: 1.0
  w_silog: 1.0                     # the paper: L1+L2 and SI-log summed 1:1, on depths / d_max
  schedule: onecycle
  hflip: true
  train_crop: [96, 192]             # random crops, as the benchmarks train
data:
  dataset: synthetic
  dataset_args: {kind: street, height: 176, width: 608, size: 200}
  subset_seed: 0
  subset_dir: outputs/subsets
  batch_size: 2
  steps_per_epoch: 50
  val_limit: 50
trainer:
  max_steps: 1500
  max_epochs: -1
  accelerator: auto
  devices: 1
  gradient_clip_val: 1.0            # clip the gradient norm: one bad batch cannot wreck the tiny model
  log_every_n_steps: 10
  default_root_dir: outputs/synthetic_street
  # fit logs its metrics as CSV beside the checkpoints: <default_root_dir>/lightning_logs/version_N/metrics.csv (the
  # logger's save_dir follows default_root_dir; validate/test/predict log only with --trainer.logger on their command
  # line). TensorBoard instead (pip install 'oasis-dc[tensorboard]'): --trainer.logger=lightning.pytorch.loggers.TensorBoardLogger
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      name: lightning_logs
  check_val_every_n_epoch: 2
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        monitor: val/rmse_mm
        mode: min
        filename: best-{step}
