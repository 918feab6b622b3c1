# nuScenes front camera (preprocessed layout): Lite-Mono at 288x512, point-list GT at 1600x900, 75 m.
seed_everything: 0
trainer:
  devices: 1
  precision: 16-mixed
  max_epochs: 10
  log_every_n_steps: 50
  default_root_dir: logs/nuscenes
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: logs
      name: nuscenes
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
data:
  class_path: dcpi.data.NuScenesDataModule
  init_args:
    data_root: data/nuscenes
    batch_size: 6
    num_workers: 8
