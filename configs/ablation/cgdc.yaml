# Table V row 'cgdc' (apply on top of a dataset config):
#   python cli.py fit --config configs/synthetic.yaml --config configs/ablation/cgdc.yaml
model:
  init_args:
    loss:
      cgdc: true
      dpc: false
      bsca: true
