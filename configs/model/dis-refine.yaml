# OpenCV DIS flow with the trainable refiner (BSCA trains it): the CPU prior.
class_path: dcpi.models.DISFlowNet
init_args:
  refine: true
