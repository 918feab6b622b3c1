# The CPU default: the procedural synthetic driving set (generated on first use), ResNet18
# without ImageNet weights, OpenCV DIS flow with the trainable refiner (BSCA).
# `python cli.py fit --config configs/synthetic.yaml` trains and prints the test table at the end
# (test_after_fit). `python cli.py test --config configs/synthetic.yaml --ckpt_path best` tests the
# best checkpoint of the newest run again (reports in logs/synthetic/version_N/test/).
# Output redirected to a log: one progress line every log_every_n_steps steps.
seed_everything: 0
test_after_fit: true
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 6
  limit_train_batches: 60
  limit_val_batches: 10
  log_every_n_steps: 10
  default_root_dir: logs/synthetic
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: logs
      name: synthetic
model:
  class_path: dcpi.module.DCPIDepth
  init_args:
    depth_net:
      class_path: dcpi.models.ResNet18DepthNet
      init_args:
        pretrained: false
    pose_net:
      class_path: dcpi.models.PoseNet
      init_args:
        pretrained: false
    flow_net:
      class_path: dcpi.models.DISFlowNet
      init_args:
        preset: medium
        refine: true
    log_images_every_n_steps: 100
data:
  class_path: dcpi.data.SyntheticDataModule
  init_args:
    data_root: data_cache/synthetic
    batch_size: 4
    num_workers: 2
