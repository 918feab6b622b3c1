# torchvision RAFT (large) with the KITTI-2015 fine-tuned weights (the paper's prior). Offline:
# download Raft_Large_Weights.C_T_SKHT_K_V2 once and set weights_path to the file instead.
class_path: dcpi.models.RAFTFlowNet
init_args:
  weights: C_T_SKHT_K_V2
