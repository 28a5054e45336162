# The every-frame polytope pool (polytope-every-frame.yaml) trained with the platform's recipe
# (sweeps/demo.yaml's fixed: the cameras side by side, each embedding dimension standardised on
# train, a state MLP of 128 units): the members that issue 34 asks the low-rate test to be rerun
# on. Its pool is `every-recipe`; replicates `--seed K` make `every-recipe-sK`. After `make demo`:
#   lit-safety sweep run experiments/specs/polytope-every-frame-recipe.yaml
#   for s in 1 2 3; do lit-safety sweep run experiments/specs/polytope-every-frame-recipe.yaml --seed $s; done
name: every-recipe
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
fixed:                  # as sweeps/demo.yaml
  camera_hidden: 64
  fusion: concat
  input_norm: standard
  state_hidden: 128
  unsafe_weight: 1.0
pairs:
  - {method: dh-polytope, backbone: ae-conv}
search:                 # as sweeps/demo.yaml
  lr: {low: 7.0e-4, high: 2.5e-3, log: true}
  weight_decay: {low: 1.0e-5, high: 1.0e-3, log: true}
  eps: {low: 0.05, high: 0.2}
  latent: {choices: [16, 32]}
