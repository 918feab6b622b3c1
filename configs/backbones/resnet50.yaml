class_path: dcpi.models.ResNet50DepthNet
init_args:
  pretrained: true
