# DDAD (preprocessed folder layout of SC-Depth / the official DCPI): Lite-Mono at 384x640,
# sparse .npz test GT, 200 m cap. The official recipe adds the pseudo-depth normal loss (0.01).
config: trainer/gpu.yaml
trainer.max_epochs: 90
trainer.default_root_dir: logs/ddad
trainer.logger.init_args.name: ddad
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net: backbones/lite-mono.yaml
    pose_net: model/posenet-imagenet.yaml
    flow_net: model/raft-kitti.yaml
    loss:
      normal_weight: 0.01
data: data/ddad.yaml
