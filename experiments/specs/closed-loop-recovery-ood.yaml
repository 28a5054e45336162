# The recovery correction out of distribution (README: "Recovery corrections"), exploratory:
# the every-frame polytope majority on the two-way road, against random recovery and random
# braking at its rate, and perfect aim with the same correction. After `make demo` and
# `lit-safety sweep run experiments/specs/polytope-every-frame.yaml` (about 2 min):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-recovery-ood.yaml
name: recovery-ood
data: data/highway-demo
reports: reports
episodes: 100           # 100 paired OOD episodes per filter
seconds: 8
seed: 20000             # the exploratory seeds (README), not a pre-registered test's
workers: 2
stall_fraction: 0.5
fallback: brake
metric: box
scenario_types:
  ood: [two-way]
filters:
  - {name: none, aggregation: none}
  - {name: oracle-recovery, aggregation: oracle-brake, correction: recovery}
  - {name: every-majority-recovery, aggregation: majority, correction: recovery, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: "random-recovery:every-majority-recovery", aggregation: random-brake, correction: recovery, rate: "match:every-majority-recovery"}
  - {name: "random-brake:every-majority-recovery", aggregation: random-brake, rate: "match:every-majority-recovery"}
