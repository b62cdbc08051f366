# The paper's own protocol (reported apart from the held-out default): stage 2 learns on the scenario's
# target trajectory itself, on the true plant, for trainer.fngs.epochs (the paper: N = 50); the last epoch is
# kept (there is no held-out set: the target is the evaluation reference). python train.py task=paper_protocol
defaults:
  - default
  - _self_
protocol: paper         # held_out or paper
