# The trained correspondence prior for the synthetic set (issue #36; weights/README.md, docs/flow.md):
# torchvision's raft_small with 3 correlation levels, run on the frames resized by 2 (128x448 for
# the 64x224 depth set), trained with supervision on a synthetic flow set of its own (seed 100,
# 96 scenes, none of the depth set's). Use it as a depth config's flow_net (BSCA unfreezes it):
#   python cli.py fit --config configs/synthetic.yaml --model.init_args.flow_net configs/model/flow-synthetic.yaml
# (paths relative to the repository root). On the staged regime's validation scenes it is not yet
# better than OpenCV DIS where the CPG stream needs it (median EPE, D^G): docs/results.md, section 3.
class_path: dcpi.flow.RAFTLevelsFlowNet
init_args:  # corr_levels 3 is the class's default
  input_scale: 2.0
  weights_path: weights/flow-synthetic-64x224.pt
