# KITTI raw (Monodepth2 layout): train on eigen_zhou, test on eigen. data_root is the KITTI raw
# root (<date>/<drive>_sync/...), the split folders hold the monodepth2/DCPI split files. The
# release's LeReS pseudo depth: <date>/<drive>_sync/image_0X/data/leres_depth/<frame>.png.
class_path: dcpi.data.KittiDataModule
init_args:
  data_root: data/kitti_raw
  split_dir: data/splits/eigen_zhou
  test_split_dir: data/splits/eigen
  batch_size: 8  # the release's scripts/training.sh; the paper states 12
  num_workers: 8
  pseudo_depth: leres_depth
