# OASIS-DC few-shot fine-tuning: NYUv2 (500 random points per frame), 1-shot. The keys below go over nyu.yaml, which
# oasis-dc reads first (the line below: `--config NAME` becomes `--config nyu.yaml --config NAME`).
# extends: nyu.yaml
data:
  shots: 1
trainer:
  max_steps: 100
  default_root_dir: outputs/nyu_1shot
  check_val_every_n_epoch: 1       # one frame holds none out: nothing to validate
  callbacks:                        # the latest steps: no held-out frame to select a best one on
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        monitor: null                   # the base monitors val/rmse_mm: a list entry's keys merge with the base's
        filename: "{step}"
