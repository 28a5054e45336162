# The every-frame polytope pool of the recipe (polytope-every-frame-recipe.yaml) with the
# moving average of the weights that sweeps/demo.yaml now gives DH and dh-polytope
# (fixed_by_method: ema 0.97; experiments/member_recipe.md): the members of the ninth
# pre-registered test (closed-loop-ema-rate-pools.yaml). Its pool is `every-ema`; replicates
# `--seed K` make `every-ema-sK`. After `make demo`:
#   lit-safety sweep run experiments/specs/polytope-every-frame-ema.yaml
#   for s in 1 2 3; do lit-safety sweep run experiments/specs/polytope-every-frame-ema.yaml --seed $s; done
name: every-ema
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
fixed_by_method:        # as sweeps/demo.yaml
  dh-polytope: {ema: 0.97}
pairs:
  - {method: dh-polytope, backbone: ae-conv}
search:                 # as sweeps/demo.yaml
  lr: {low: 7.0e-4, high: 2.5e-3, log: true}
  weight_decay: {low: 1.0e-5, high: 1.0e-3, log: true}
  eps: {low: 0.05, high: 0.2}
  latent: {choices: [16, 32]}
