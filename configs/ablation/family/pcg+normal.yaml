# The SC-DepthV3-style family of the paper's Table V: the PCG stream plus the normal loss on the
# synthetic set's pseudo depth (written beside its training frames before Stage A). Apply after the
# data set's config, before a row:
#   python benchmarks/ablation.py --family configs/ablation/family/pcg+normal.yaml
model:
  init_args:
    loss:
      normal_weight: 0.01
data:
  init_args:
    pseudo_depth: leres_depth
