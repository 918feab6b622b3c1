# The procedural synthetic driving set, generated into data_cache/synthetic on first use.
class_path: dcpi.data.SyntheticDataModule
init_args:
  batch_size: 4
  num_workers: 2
