# Waymo front camera, preprocessed folder layout: 320x480, point-list test GT at 1920x1280 (75 m).
class_path: dcpi.data.FolderDataModule
init_args:
  data_root: data/waymo
  height: 320
  width: 480
  gt_format: points
  gt_size: [1280, 1920]
  eval_protocol: waymo
  batch_size: 6
  num_workers: 8
