# The CPU default: the procedural synthetic driving set (64x224, generated on first use), ResNet18
# without ImageNet weights, OpenCV DIS flow with the trainable refiner (BSCA).
# `python cli.py fit --config configs/synthetic.yaml` trains and prints the test table at the end
# (test_after_fit). `python cli.py test --config configs/synthetic.yaml --ckpt_path best` tests the
# best checkpoint of the newest run again (reports in logs/synthetic/version_N/test/).
# Output redirected to a log: one progress line every log_every_n_steps steps.
seed_everything: 0
test_after_fit: true
trainer:
  devices: 1
  # the budget of the README's main job (about 10 min on 2 cores, data generation included):
  # 5 epochs x 38 steps (the whole training set) of batch 8; CPG on from epoch 1, DPC in the last
  # epoch; the gradient norm clipped at 1 (from scratch, without it a run can collapse to a
  # constant depth: docs/results.md, section 3)
  max_epochs: 5
  limit_train_batches: 50
  gradient_clip_val: 1.0
  limit_val_batches: 5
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
    pose_net:
      class_path: dcpi.models.PoseNet
      init_args:
        # a forward-driving start (docs/results.md, section 3): the untrained PoseNet's ~0
        # translation sets a depth scale whose near range falls below min_depth
        init_translation: [0.0, 0.0, -0.05]
    flow_net: model/dis-refine.yaml
    # 3e-4 instead of the paper's 1e-4: from scratch (no ImageNet weights) the PCG stream starts to
    # learn after ~200 steps at 3e-4 (docs/results.md, section 3); 1e-3 collapsed to a constant
    optim:
      lr: 3.0e-4
    log_images_every_n_steps: 100
data: data/synthetic.yaml
