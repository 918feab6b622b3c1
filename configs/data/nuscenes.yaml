# nuScenes front camera, preprocessed folder layout: 288x512, point-list test GT at 1600x900 (75 m).
class_path: dcpi.data.FolderDataModule
init_args:
  data_root: data/nuscenes
  height: 288
  width: 512
  gt_format: points
  gt_size: [900, 1600]
  eval_protocol: nuscenes
  batch_size: 6
  num_workers: 8
