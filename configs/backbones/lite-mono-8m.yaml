# The release initialises Lite-Mono-8M from ImageNet (--mypretrain lite-mono-8m-pretrain.pth, the
# weights linked from the Lite-Mono repository's README). They are a separate download: set
# weights_path to the file (--model.init_args.depth_net.init_args.weights_path FILE); without it
# the encoder starts from a random init, which is not the paper's recipe.
class_path: dcpi.models.LiteMono
init_args:
  variant: lite-mono-8m
  # weights_path: FILE  (the ImageNet weights)
