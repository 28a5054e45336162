# The demo sweep's SABLAS pairs with the derivative hinge's weight 3: measured and not kept
# (experiments/member_recipe.md, "What was tried for the CBF members and not kept").
#   lit-safety sweep run experiments/specs/demo-sdw.yaml            (and --seed 1, --seed 2)
name: demo-sdw
data: data/highway-demo
ood_towns: [two-way, exit]
objective: val/bal_acc       # mean of state and action balanced accuracy (action only for DH)
trials: 5
pool_size: 5
max_epochs: 15          # the authors' setting
batch_size: 48
seed: 0
pruning: false          # five trials is too few for the median to mean much
fixed:
  # each camera's projection: 64 units, not the platform's 16. On this data, 16 lost 3-4.5
  # points of test action accuracy and 9 of state accuracy (docs: measured)
  camera_hidden: 64
  # the platform's recipe, not the paper's (experiments/member_recipe.md): the cameras side by
  # side instead of their attention-weighted sum, each embedding dimension standardised on the
  # training frames instead of a LayerNorm per embedding, and a state MLP of 128 units. Together
  # +3 to +5 points of IND test action accuracy for every method, paired, which brings the
  # members level with a linear probe of the same embeddings
  fusion: concat
  input_norm: standard
  state_hidden: 128
  # the hinges are already averaged per class, so 1 is the balanced weight. Searched over
  # 0.5-1.5, 10 of 50 members collapsed to one answer (Table 1's one-class count); in a DH
  # random-vit sweep the two that did had 0.52 and 1.29. Fixed at 1: 1 of 50 (docs)
  unsafe_weight: 1.0
  derivative_weight: 3.0
pairs:
  - {method: sablas, backbone: ae-conv}
  - {method: sablas, backbone: random-vit}
search:
  # measured on this data (single iDBF random-vit members, val action accuracy, 2 seeds): 54 at
  # 5e-3, 58-60 at 3e-3, 58-61 at 1e-3 and 2e-3, 58-59 at 5e-4 (docs)
  lr: {low: 7.0e-4, high: 2.5e-3, log: true}
  weight_decay: {low: 1.0e-5, high: 1.0e-3, log: true}
  eps: {low: 0.05, high: 0.2}
  latent: {choices: [16, 32]}
