# DDAD, preprocessed folder layout (SC-Depth / the official DCPI): 384x640, sparse .npz test GT
# (200 m), LeReS pseudo depth in training/<scene>/leres_depth/.
class_path: dcpi.data.FolderDataModule
init_args:
  data_root: data/ddad
  height: 384
  gt_format: sparse_npz
  eval_protocol: ddad
  pseudo_depth: leres_depth
  batch_size: 4
  num_workers: 8
