# The oracle prior: the synthetic set's GT flow as the FlowNet (no parameters: BSCA trains nothing).
# It separates what the CPG losses can do from what a given prior lets them do. For the rows with
# the CPG stream (the PCG-only baseline has no prior to replace):
#   python benchmarks/ablation.py --cpg-config configs/ablation/prior/gt_flow.yaml --results-dir ...
model:
  init_args:
    flow_net:
      class_path: dcpi.experiments.oracles.OracleFlow
