# The paper's IND/OOD set-up (Table 2): members trained on four IND towns only; the three held-out
# towns form the ood_test split. Adjust ood_towns to the towns of your DeepAccident copy.
name: ood
data: /path/to/DeepAccident
ood_towns: [Town05, Town06, Town07]
objective: val/bal_acc
trials: 10
pool_size: 5
max_epochs: 15
batch_size: 48
seed: 2
pruning: true
grid:
  methods: [idbf, sablas]
  backbones: [vc1-vitb]
search:
  lr: {low: 3.0e-4, high: 3.0e-3, log: true}
  weight_decay: {low: 1.0e-4, high: 1.0e-2, log: true}
  eps: {low: 0.05, high: 0.2}
  unsafe_weight: {low: 0.5, high: 1.5}  # the hinges are already class-balanced
  # the platform's encoder settings (sweeps/demo.yaml fixes them; experiments/member_recipe.md):
  # measured on the embedded default only, so the sweep chooses between them and the paper's
  # (attention, layer) on DeepAccident
  fusion: {choices: [attention, concat]}
  input_norm: {choices: [layer, standard]}
