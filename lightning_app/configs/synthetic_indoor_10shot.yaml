# OASIS-DC few-shot fine-tuning: generated NYU-like rooms (a simulation, no download), 10-shot. The keys below go over
# synthetic_indoor.yaml, which oasis-dc reads first (the line below: `--config NAME` becomes `--config
# synthetic_indoor.yaml --config NAME`).
# extends: synthetic_indoor.yaml
data:
  shots: 10
trainer:
  max_steps: 600
  default_root_dir: outputs/synthetic_indoor_10shot
