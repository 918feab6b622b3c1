# DIML (zero-shot test set), folder layout: dense .npy GT, network input 192x640 (the KITTI models').
class_path: dcpi.data.FolderDataModule
init_args:
  data_root: data/diml
  eval_protocol: diml
