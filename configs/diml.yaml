# Zero-shot DIML test of a KITTI-trained model:
#   python cli.py test --config configs/diml.yaml --ckpt_path <kitti checkpoint>
config: trainer/gpu.yaml
trainer.max_epochs: 1
trainer.default_root_dir: logs/diml
trainer.logger.init_args.name: diml
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net: backbones/lite-mono-8m.yaml
    pose_net: model/posenet-imagenet.yaml
    flow_net: model/raft-kitti.yaml
data: data/diml.yaml
