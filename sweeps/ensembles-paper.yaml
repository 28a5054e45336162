# Every ensemble of the paper's Table 1 and Table 2, from the pools that sweeps/paper.yaml and paper-large.yaml make (Table 2 needs sweeps/paper-ood.yaml: set pool: ood and ood_towns).
name: paper
data: /path/to/DeepAccident
ood_towns: []
pool: paper
methods: [idbf, sablas, dh]
backbones: [vc1-vitb, clip-vit-b32]
large: {methods: [idbf, sablas], backbone: vc1-vitb, heads: [deeper, wider]}
table2: {backbone: vc1-vitb, methods: [sablas, idbf]}
consensus:
  # the paper: a safe-action expert and an unsafe-action expert, or two balanced members
  specialized:
    m1: {model: sablas-clip-vit-b32, pool: paper}
    m2: {model: dh-clip-vit-b32, pool: paper}
  non_specialized:
    m1: {model: idbf-vc1-vitb, pool: paper}
    m2: {model: sablas-vc1-vitb, pool: paper}
bootstrap: 200
weights: {steps: 300, lr: 0.05}
reports: reports
