# OASIS-DC few-shot fine-tuning: generated NYU-like rooms (a simulation, no download), 1-shot. The keys below go over
# synthetic_indoor.yaml, which oasis-dc reads first (the line below: `--config NAME` becomes `--config
# synthetic_indoor.yaml --config NAME`).
# extends: synthetic_indoor.yaml
model:
  train_residual: false            # one frame: the residual overfits it (docs/results/index.md); the refiner still learns
data:
  shots: 1
trainer:
  max_steps: 300
  default_root_dir: outputs/synthetic_indoor_1shot
  check_val_every_n_epoch: 1       # one frame holds none out: nothing to validate
  callbacks:                        # the latest steps: no held-out frame to select a best one on
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        monitor: null                   # the base monitors val/rmse_mm: a list entry's keys merge with the base's
        filename: "{step}"
