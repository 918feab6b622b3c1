# KITTI raw, Eigen split: train on eigen_zhou, test on eigen (697 images, Garg crop, 80 m).
# Set data_root to the KITTI raw root (<date>/<drive>_sync/...) and the split folders to the
# monodepth2/DCPI split files (e.g. shared/data/splits/eigen_zhou and .../eigen).
# Test GT: `python cli.py export-gt --data-root KITTI_RAW --split-file splits/eigen/test_files.txt --out gt_depths.npz`
# writes gt_depths.npz; or leave gt auto (velodyne).
# The release's KITTI recipe (its scripts/training.sh and options.py; docs/fidelity.md): fp32,
# batch 8, depth range 0.1-80 m, Lite-Mono-8M from its ImageNet weights.
config: trainer/gpu.yaml
trainer.max_epochs: 30
trainer.precision: 32  # the release trains in fp32 (RAFT's mixed precision off); --trainer.precision 16-mixed for AMP
trainer.default_root_dir: logs/kitti
trainer.logger.init_args.name: kitti
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net: backbones/lite-mono-8m.yaml
    pose_net: model/posenet-imagenet.yaml
    flow_net: model/raft-kitti.yaml
    # the release's KITTI script: the pseudo-depth normal loss (SC-DepthV3), weight 0.01
    loss:
      normal_weight: 0.01
      max_depth: 80.0  # the release's disp_to_depth range 0.1-80 m (our default elsewhere: 100)
data: data/kitti.yaml  # batch 8, the release's training.sh (the paper states 12)
