# Zero-shot Make3D test of a KITTI-trained model:
#   python cli.py test --config configs/make3d.yaml --ckpt_path <kitti checkpoint>
config: trainer/gpu.yaml
trainer.max_epochs: 1
trainer.default_root_dir: logs/make3d
trainer.logger.init_args.name: make3d
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net: backbones/lite-mono-8m.yaml
    pose_net: model/posenet-imagenet.yaml
    flow_net: model/raft-kitti.yaml
data: data/make3d.yaml
