# OASIS-DC few-shot fine-tuning: NYUv2 (500 random points per frame), one sequence. The keys below go over nyu.yaml,
# which oasis-dc reads first (the line below: `--config NAME` becomes `--config nyu.yaml --config NAME`).
# extends: nyu.yaml
data:
  one_sequence: true
  sequence: null                  # null: drawn with subset_seed
trainer:
  max_steps: 3000
  default_root_dir: outputs/nyu_1seq
