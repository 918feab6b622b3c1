# Make3D Test134 (zero-shot test set): Test134/*.jpg and Gridlaserdata/depth_sph_corr-*.mat.
class_path: dcpi.data.Make3DDataModule
init_args:
  data_root: data/make3d
  split_file: data/splits/make3d/test_files.txt
