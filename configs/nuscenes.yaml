# nuScenes front camera (preprocessed layout): Lite-Mono at 288x512, point-list GT at 1600x900, 75 m.
config: trainer/gpu.yaml
trainer.max_epochs: 10
trainer.default_root_dir: logs/nuscenes
trainer.logger.init_args.name: nuscenes
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net: backbones/lite-mono.yaml
    pose_net: model/posenet-imagenet.yaml
    flow_net: model/raft-kitti.yaml
data: data/nuscenes.yaml
