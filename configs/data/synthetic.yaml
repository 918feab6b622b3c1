# The procedural synthetic driving set of the README's main job, generated into data_cache/synthetic
# on first use: 8 + 2 + 2 scenes of 40 frames at 64x224, with 3x the default texture contrast (the
# same scenes, motion and GT; docs/results.md, sections 3 and 4: at the default contrast a from-scratch
# ResNet18 learns little or collapses within the job's budget). An existing set made with other
# parameters is an error that names its meta.json.
class_path: dcpi.data.SyntheticDataModule
init_args:
  height: 64
  width: 224
  texture_contrast: 3.0
  batch_size: 8
  num_workers: 2
