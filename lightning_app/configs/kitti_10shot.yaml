# OASIS-DC few-shot fine-tuning: KITTI depth completion, 10-shot. The keys below go over kitti.yaml, which oasis-dc
# reads first (the line below: `--config NAME` becomes `--config kitti.yaml --config NAME`).
# extends: kitti.yaml
data:
  shots: 10
trainer:
  max_steps: 1000
  default_root_dir: outputs/kitti_10shot
