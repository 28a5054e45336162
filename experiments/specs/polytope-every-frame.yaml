# The demo's dh-polytope ae-conv pair, trained on every frame (match_controls: false) instead of
# the control-matched ones: members that aim better in closed loop and correct less (README:
# "Braking corrections"). Its pool is `every`; run after `make demo` (under a minute on 2 cores):
#   lit-safety sweep run experiments/specs/polytope-every-frame.yaml
name: every
data: data/highway-demo
ood_towns: [two-way, exit]
match_controls: false
objective: val/bal_acc
trials: 5
pool_size: 5
max_epochs: 15
batch_size: 48
seed: 0
pruning: false
fixed:
  camera_hidden: 64     # as sweeps/demo.yaml
  unsafe_weight: 1.0
pairs:
  - {method: dh-polytope, backbone: ae-conv}
search:                 # as sweeps/demo.yaml
  lr: {low: 7.0e-4, high: 2.5e-3, log: true}
  weight_decay: {low: 1.0e-5, high: 1.0e-3, log: true}
  eps: {low: 0.05, high: 0.2}
  latent: {choices: [16, 32]}
