# ImageNet weights for Lite-Mono are a separate download: set weights_path to the file.
class_path: dcpi.models.LiteMono
init_args:
  variant: lite-mono-tiny
  # weights_path: FILE  (the ImageNet weights)
