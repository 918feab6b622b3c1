# Table V row 'dpc' (apply on top of a dataset config):
#   python cli.py fit --config configs/synthetic.yaml --config configs/ablation/dpc.yaml
model:
  init_args:
    loss:
      cgdc: false
      dpc: true
      bsca: true
