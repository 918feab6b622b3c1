# Monodepth2's PoseNet with the ImageNet-pretrained ResNet-18 encoder (the paper's).
class_path: dcpi.models.PoseNet
init_args:
  pretrained: true
