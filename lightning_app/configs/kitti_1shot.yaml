# OASIS-DC few-shot fine-tuning: KITTI depth completion, 1-shot. The keys below go over kitti.yaml, which oasis-dc
# reads first (the line below: `--config NAME` becomes `--config kitti.yaml --config NAME`).
# extends: kitti.yaml
data:
  shots: 1
trainer:
  max_steps: 100
  default_root_dir: outputs/kitti_1shot
  check_val_every_n_epoch: 1       # one frame holds none out: nothing to validate
  callbacks:                        # the latest steps: no held-out frame to select a best one on
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        monitor: null                   # the base monitors val/rmse_mm: a list entry's keys merge with the base's
        filename: "{step}"
