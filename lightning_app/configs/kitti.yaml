# OASIS-DC fine-tuning: KITTI depth completion, on the whole training split (3000 steps). The few-shot regimes
# (kitti_1shot, kitti_10shot, kitti_100shot, kitti_1seq) extend this file: the same model, loss, optimiser and batch;
# only the subset and the step budget change.
seed_everything: 0
model:
  d_max: 80.0
  lr: 0.002
  weight_decay: 0.0001
  w_l1l2: 1.0
  w_silog: 1.0                     # the paper: L1+L2 and SI-log summed 1:1, on depths / d_max
  schedule: onecycle
  hflip: true
  anchor_filter: false              # true: drop LiDAR points seen through foreground edges (docs/anchors.md)
data:
  dataset: kitti
  root: data/kitti_depth            # data_depth_velodyne/, data_depth_annotated/, depth_selection/
  dataset_args:
    raw_root: data/kitti_raw        # <date>/<drive>/image_0{2,3}/data/*.png
    crop_size: [352, 1216]          # bottom-centre crop
  relative: data/kitti_relative     # maps from `oasis-dc precompute-mde` (Depth Anything V2: disparity)
  splits: {train: train, val: val_selection_cropped, test: val_selection_cropped, predict: test}
  subset_seed: 0
  subset_dir: outputs/subsets
  batch_size: 2
  steps_per_epoch: 50
  val_limit: 50
trainer:
  max_steps: 3000
  max_epochs: -1
  accelerator: auto
  devices: 1
  gradient_clip_val: 1.0            # clip the gradient norm: one bad batch cannot wreck the tiny model
  log_every_n_steps: 10
  default_root_dir: outputs/kitti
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
