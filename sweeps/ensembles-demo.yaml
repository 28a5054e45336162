# Every ensemble of the paper's Table 1 and Table 2, from the pools that sweeps/demo.yaml makes.
name: demo
data: data/highway-demo
ood_towns: [two-way, exit]
pool: demo
methods: [idbf, sablas, dh, dh-polytope]
# the paper's method rows, and the polytope's own (its members vote and average as any member)
method_combos: [[idbf], [sablas], [dh], [dh-polytope], [sablas, idbf, dh], [sablas, idbf]]
backbones: [ae-conv, random-vit]
large: {methods: [idbf, sablas], backbone: ae-conv, heads: [deeper, wider]}
table2: {backbone: ae-conv, methods: [sablas, idbf]}
consensus:
  # the paper: a safe-action expert and an unsafe-action expert, or two balanced members
  specialized:
    m1: {model: sablas-random-vit, pool: demo}
    m2: {model: dh-random-vit, pool: demo}
  non_specialized:
    m1: {model: idbf-ae-conv, pool: demo}
    m2: {model: sablas-ae-conv, pool: demo}
bootstrap: 2000          # scenario-level resamples per interval
weights: {steps: 300, lr: 0.05}
reports: reports
# perfect perception: members on the label files' object lines (the demo's reference stage)
references:
  IDBF ground truth: {model: idbf-objects, alias: reference}
  DH ground truth: {model: dh-objects, alias: reference}
