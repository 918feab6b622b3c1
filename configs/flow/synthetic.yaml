# Supervised flow pretraining on the synthetic set (issue #36, docs/flow.md): torchvision's raft_small
# from scratch with 3 correlation levels (dcpi.flow.RAFTLevelsFlowNet: it runs at the depth job's 64x224
# as it is; torchvision's 4 levels need 128 px), RAFT's sequence loss (gamma 0.8), AdamW + one-cycle
# (lr 4e-4), the gradient norm clipped at 1. The flow set, data_cache/synthetic_flow, is generated on
# first use (seed 100, 24 + 2 scenes of 20 frames, purpose "flow") at the size, texture contrast and
# format of the depth set in data_cache/synthetic (make that one first: the main job does), shares no
# scene with it, and the test runs on the depth set's validation scenes.
# Train: `python cli.py fit --config configs/flow/synthetic.yaml` (docs/flow.md)
# Test: `python cli.py test --config configs/flow/synthetic.yaml --ckpt_path best`
# FlowTraining.save_flow_weights / dcpi.flow.export_flow_weights write the prior's weights file.
seed_everything: 0
trainer:
  devices: 1
  max_epochs: 20
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  default_root_dir: logs/flow_synthetic
  callbacks:
    - class_path: dcpi.flow.FlowCurve  # <log_dir>/flow_curve.csv and .png after each validation
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: logs
      name: flow_synthetic
model:
  class_path: dcpi.flow.FlowTraining
  init_args:
    flow_net:
      class_path: dcpi.flow.RAFTLevelsFlowNet
data:
  class_path: dcpi.flow.SyntheticFlowDataModule
  init_args:
    batch_size: 8
    val_batch_size: 8
