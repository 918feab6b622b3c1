# Waymo front camera (preprocessed layout): Lite-Mono at 320x480, point-list GT at 1920x1280, 75 m.
config: trainer/gpu.yaml
trainer.max_epochs: 10
trainer.default_root_dir: logs/waymo
trainer.logger.init_args.name: waymo
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net: backbones/lite-mono.yaml
    pose_net: model/posenet-imagenet.yaml
    flow_net: model/raft-kitti.yaml
data: data/waymo.yaml
