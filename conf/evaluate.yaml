# python evaluate.py run_dir=<train run dir>: reload checkpoints, run the paper scenarios.
defaults:
  - scenario: case1_sine
  - _self_

run_dir: null           # a train run dir (reads .hydra/config.yaml and checkpoints/)
checkpoint: null        # or one checkpoint file (fngs.pt / last.pt) inside a run dir
scenario_name: null     # "all" runs every scenario of conf/scenario; null: the scenario group above
device: cpu             # torch device
dtype: float64          # float32 or float64

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
