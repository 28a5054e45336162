# Is the learned filter better than braking at random at *any* intervention rate, not only at
# its own? The average of the demo's iDBF pool at three operating points (``margin``: each row
# asks a·u + b >= margin; positive: more interventions), each against random braking matched to
# its rate, on the same seeded IND episodes. Run after `make demo` (README: "Operating points"):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-operating-points.yaml
name: operating-points
data: data/highway-demo
reports: reports
episodes: 20            # per scenario type: 40 paired episodes per filter
seconds: 8
seed: 20000             # not the demo's seeds: the margins were read off its unfiltered episodes (README)
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: idbf-average, aggregation: average, members: [{model: idbf-ae-conv, pool: demo}]}
  - {name: idbf-average@+0.093, aggregation: average, margin: 0.093, members: [{model: idbf-ae-conv, pool: demo}]}
  - {name: idbf-average@+0.098, aggregation: average, margin: 0.098, members: [{model: idbf-ae-conv, pool: demo}]}
  - {name: random-brake:idbf-average, aggregation: random-brake, rate: "match:idbf-average"}
  - {name: random-brake:idbf-average@+0.093, aggregation: random-brake, rate: "match:idbf-average@+0.093"}
  - {name: random-brake:idbf-average@+0.098, aggregation: random-brake, rate: "match:idbf-average@+0.098"}
  # perfect perception that can only brake, and random braking at its rate: what targeting
  # alone buys a brake-only filter
  - {name: oracle-brake, aggregation: oracle-brake}
  - {name: random-brake:oracle-brake, aggregation: random-brake, rate: "match:oracle-brake"}
  # no perception but learned, at the same three rates
  - {name: control-risk:idbf-average, aggregation: control-risk, rate: "match:idbf-average"}
  - {name: control-risk:idbf-average@+0.093, aggregation: control-risk, rate: "match:idbf-average@+0.093"}
  - {name: control-risk:idbf-average@+0.098, aggregation: control-risk, rate: "match:idbf-average@+0.098"}
