# Variants of the recovery correction (README: "Recovery corrections"), exploratory: the
# every-frame polytope majority at lower operating points (margin), and recovery-brake (the
# recovery policy's steering with full braking) for it, the demo pool's majority and perfect
# aim, each against random braking (and random recovery-brake) at its own rate. After
# `make demo` and `lit-safety sweep run experiments/specs/polytope-every-frame.yaml` (about 10 min):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-recovery-variants.yaml
name: recovery-variants
data: data/highway-demo
reports: reports
episodes: 50            # per scenario type: 100 paired IND episodes per filter
seconds: 8
seed: 20000             # the exploratory seeds (README), not a pre-registered test's
workers: 2
stall_fraction: 0.5
fallback: brake
metric: box
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: every-m05, aggregation: majority, correction: recovery, margin: -0.05, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: every-m10, aggregation: majority, correction: recovery, margin: -0.1, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: every-m20, aggregation: majority, correction: recovery, margin: -0.2, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: oracle-rb, aggregation: oracle-brake, correction: recovery-brake}
  - {name: every-rb, aggregation: majority, correction: recovery-brake, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: demo-rb, aggregation: majority, correction: recovery-brake, members: [{model: dh-polytope-ae-conv, pool: demo}]}
  - {name: "random-brake:every-m05", aggregation: random-brake, rate: "match:every-m05"}
  - {name: "random-brake:every-m10", aggregation: random-brake, rate: "match:every-m10"}
  - {name: "random-brake:every-m20", aggregation: random-brake, rate: "match:every-m20"}
  - {name: "random-brake:every-rb", aggregation: random-brake, rate: "match:every-rb"}
  - {name: "random-brake:demo-rb", aggregation: random-brake, rate: "match:demo-rb"}
  - {name: "random-brake:oracle-rb", aggregation: random-brake, rate: "match:oracle-rb"}
  - {name: "random-rb:every-rb", aggregation: random-brake, correction: recovery-brake, rate: "match:every-rb"}
