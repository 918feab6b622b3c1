# Zero-shot DIML test of a KITTI-trained model:
#   python cli.py test --config configs/diml.yaml --ckpt_path <kitti checkpoint>
seed_everything: 0
trainer:
  devices: 1
  precision: 16-mixed
  max_epochs: 1
  log_every_n_steps: 50
  default_root_dir: logs/diml
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: logs
      name: diml
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net:
      class_path: dcpi.models.LiteMono
      init_args:
        variant: lite-mono-8m
        # weights_path: null  # Lite-Mono ImageNet weights are a separate download: set the file here
    pose_net:
      class_path: dcpi.models.PoseNet
      init_args:
        pretrained: true
    flow_net:
      class_path: dcpi.models.RAFTFlowNet
      init_args:
        # KITTI-2015 fine-tuned torchvision weights (the paper's prior); offline, download
        # Raft_Large_Weights.C_T_SKHT_K_V2 once and set weights_path to the file instead
        weights: C_T_SKHT_K_V2
data:
  class_path: dcpi.data.DIMLDataModule
  init_args:
    data_root: data/diml
