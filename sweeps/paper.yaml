# The paper's grid (Table 1): iDBF, SABLAS and DH x CLIP and VC-1, five members per pair, each
# with its own seed and hyper-parameters. Point `data` at DeepAccident and embed it first:
#   lit-safety embed --data $DATA --backbone clip-vit-b32 vc1-vitb
name: paper
data: /path/to/DeepAccident
objective: val/bal_acc
trials: 10
pool_size: 5
max_epochs: 15          # the authors' setting
batch_size: 48
seed: 0
pruning: true
grid:
  methods: [idbf, sablas, dh]
  backbones: [clip-vit-b32, vc1-vitb]
search:
  lr: {low: 3.0e-4, high: 3.0e-3, log: true}
  weight_decay: {low: 1.0e-4, high: 1.0e-2, log: true}
  eps: {low: 0.05, high: 0.2}
  unsafe_weight: {low: 0.5, high: 1.5}  # the hinges are already class-balanced
  latent: {choices: [16, 32]}
  alpha: {choices: [0.5, 1.0]}
  # the platform's encoder settings (sweeps/demo.yaml fixes them; experiments/member_recipe.md):
  # measured on the embedded default only, so the sweep chooses between them and the paper's
  # (attention, layer) on DeepAccident
  fusion: {choices: [attention, concat]}
  input_norm: {choices: [layer, standard]}
  # the platform's moving average of the weights (sweeps/demo.yaml fixes it for DH only): on
  # the embedded default it helped DH and cost the CBFs a point, so here the search chooses
  ema: {choices: [0.0, 0.97]}
