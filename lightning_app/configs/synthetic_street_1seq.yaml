# OASIS-DC few-shot fine-tuning: generated KITTI-like street scenes (a simulation, no download), one sequence. The
# keys below go over synthetic_street.yaml, which oasis-dc reads first (the line below: `--config NAME` becomes
# `--config synthetic_street.yaml --config NAME`).
# extends: synthetic_street.yaml
data:
  one_sequence: true
  sequence: null                  # null: drawn with subset_seed
trainer:
  max_steps: 1500
  default_root_dir: outputs/synthetic_street_1seq
