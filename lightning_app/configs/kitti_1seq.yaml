# OASIS-DC few-shot fine-tuning: KITTI depth completion, one sequence. The keys below go over kitti.yaml, which oasis-
# dc reads first (the line below: `--config NAME` becomes `--config kitti.yaml --config NAME`).
# extends: kitti.yaml
data:
  one_sequence: true
  sequence: null                  # null: drawn with subset_seed
trainer:
  max_steps: 3000
  default_root_dir: outputs/kitti_1seq
