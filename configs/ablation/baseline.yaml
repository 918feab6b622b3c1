# Table V row 'baseline' (apply on top of a dataset config):
#   python cli.py fit --config configs/synthetic.yaml --config configs/ablation/baseline.yaml
model:
  init_args:
    loss:
      cgdc: false
      dpc: false
      bsca: false
