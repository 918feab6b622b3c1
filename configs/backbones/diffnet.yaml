class_path: dcpi.models.DIFFNet
init_args:
  pretrained: true
