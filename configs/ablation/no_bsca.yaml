# Table V row 'no_bsca' (apply on top of a dataset config):
#   python cli.py fit --config configs/synthetic.yaml --config configs/ablation/no_bsca.yaml
model:
  init_args:
    loss:
      cgdc: true
      dpc: true
      bsca: false
