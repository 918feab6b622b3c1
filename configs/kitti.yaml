# KITTI raw, Eigen split: train on eigen_zhou, test on eigen (697 images, Garg crop, 80 m).
# Set data_root to the KITTI raw root (<date>/<drive>_sync/...) and the split folders to the
# monodepth2/DCPI split files (e.g. shared/data/splits/eigen_zhou and .../eigen).
# Test GT: `python cli.py export-gt --data-root KITTI_RAW --split-file splits/eigen/test_files.txt --out gt_depths.npz`
# writes gt_depths.npz; or leave gt auto (velodyne).
seed_everything: 0
trainer:
  devices: 1
  precision: 16-mixed
  max_epochs: 30
  log_every_n_steps: 50
  default_root_dir: logs/kitti
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: logs
      name: kitti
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
  class_path: dcpi.data.KittiDataModule
  init_args:
    data_root: data/kitti_raw
    split_dir: data/splits/eigen_zhou
    test_split_dir: data/splits/eigen
    num_workers: 8
