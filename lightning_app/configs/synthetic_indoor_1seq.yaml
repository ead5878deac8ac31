# OASIS-DC few-shot fine-tuning: generated NYU-like rooms (a simulation, no download), one sequence. The keys below go
# over synthetic_indoor.yaml, which oasis-dc reads first (the line below: `--config NAME` becomes `--config
# synthetic_indoor.yaml --config NAME`).
# extends: synthetic_indoor.yaml
data:
  one_sequence: true
  sequence: null                  # null: drawn with subset_seed
trainer:
  max_steps: 1500
  default_root_dir: outputs/synthetic_indoor_1seq
