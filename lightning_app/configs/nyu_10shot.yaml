# OASIS-DC few-shot fine-tuning: NYUv2 (500 random points per frame), 10-shot. The keys below go over nyu.yaml, which
# oasis-dc reads first (the line below: `--config NAME` becomes `--config nyu.yaml --config NAME`).
# extends: nyu.yaml
data:
  shots: 10
trainer:
  max_steps: 1000
  default_root_dir: outputs/nyu_10shot
