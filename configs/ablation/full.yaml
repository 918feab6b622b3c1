# Table V row 'full' (apply on top of a dataset config):
#   python cli.py fit --config configs/synthetic.yaml --config configs/ablation/full.yaml
model:
  init_args:
    loss:
      cgdc: true
      dpc: true
      bsca: true
