# Does aim pay when an intervention hands the car to the labels' recovery policy (follow the
# closest lane, keep the speed, IDM braking for the car ahead; `correction: recovery`) instead
# of braking? Perfect aim (oracle-brake) and the polytope majorities of the demo's pool and of
# the every-frame pool, each against random interventions of the same kind at its own rate.
# Exploratory (README: "Recovery corrections"). After `make demo` and
#   lit-safety sweep run experiments/specs/polytope-every-frame.yaml
#   lit-safety closed-loop --filter experiments/specs/closed-loop-recovery.yaml
name: recovery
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
  - {name: oracle-recovery, aggregation: oracle-brake, correction: recovery}
  - {name: polytope-majority-recovery, aggregation: majority, correction: recovery, members: [{model: dh-polytope-ae-conv, pool: demo}]}
  - {name: every-majority-recovery, aggregation: majority, correction: recovery, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: random-recovery:oracle-recovery, aggregation: random-brake, correction: recovery, rate: "match:oracle-recovery"}
  - {name: random-recovery:polytope-majority-recovery, aggregation: random-brake, correction: recovery, rate: "match:polytope-majority-recovery"}
  - {name: random-recovery:every-majority-recovery, aggregation: random-brake, correction: recovery, rate: "match:every-majority-recovery"}
  - {name: random-brake:every-majority-recovery, aggregation: random-brake, rate: "match:every-majority-recovery"}
