# OASIS-DC few-shot fine-tuning: generated KITTI-like street scenes (a simulation, no download), 10-shot. The keys
# below go over synthetic_street.yaml, which oasis-dc reads first (the line below: `--config NAME` becomes `--config
# synthetic_street.yaml --config NAME`).
# extends: synthetic_street.yaml
data:
  shots: 10
trainer:
  max_steps: 600
  default_root_dir: outputs/synthetic_street_10shot
