class_path: dcpi.models.ResNet18DepthNet
init_args:
  pretrained: true
