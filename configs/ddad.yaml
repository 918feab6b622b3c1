# DDAD (preprocessed folder layout of SC-Depth / the official DCPI): Lite-Mono at 384x640,
# sparse .npz test GT, 200 m cap. The official recipe adds the pseudo-depth normal loss (0.01).
seed_everything: 0
trainer:
  devices: 1
  precision: 16-mixed
  max_epochs: 90
  log_every_n_steps: 50
  default_root_dir: logs/ddad
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: logs
      name: ddad
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net:
      class_path: dcpi.models.LiteMono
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
    loss:
      normal_weight: 0.01
data:
  class_path: dcpi.data.DDADDataModule
  init_args:
    data_root: data/ddad
    batch_size: 4
    num_workers: 8
    pseudo_depth: leres_depth
