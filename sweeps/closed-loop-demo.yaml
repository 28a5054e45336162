# Closed-loop evaluation of filters built from the demo pools (sweeps/demo.yaml), in highway-env.
# Every filter drives the same seeded episodes; the baselines are what a learned filter must beat.
name: demo
data: data/highway-demo
reports: reports
episodes: 12            # per scenario type: 36 paired episodes per filter
seconds: 8
seed: 10000
workers: 2
stall_fraction: 0.5     # an episode stalls if it travels less than half the unfiltered car's distance
fallback: brake         # an infeasible QP brakes with the reference steering (qp.FALLBACKS)
metric: longitudinal    # the QP corrects the acceleration; the steering stays the driver's (docs: measured)
scenario_types:
  ind: [highway, merge]
  ood: [two-way]
filters:
  - {name: none, aggregation: none}
  - {name: no-accel, aggregation: no-accel}
  - {name: oracle, aggregation: oracle}
  - {name: idbf-member, aggregation: member, members: [{model: idbf-ae-conv, pool: demo}]}
  - {name: idbf-average, aggregation: average, members: [{model: idbf-ae-conv, pool: demo}]}
  - name: cbf-majority
    aggregation: majority
    members: [{model: idbf-ae-conv, pool: demo}, {model: sablas-ae-conv, pool: demo}]
  # two rows per member, a polygon of controls: the QP may correct the steering too (box metric)
  - name: polytope-majority
    aggregation: majority
    metric: box
    members: [{model: dh-polytope-ae-conv, pool: demo}]
  # a registered ensemble by alias (lit-safety ensembles registers every Table 1 row)
  - name: weighted-cbf
    ensemble: {model: ensemble-demo, alias: weighted-sablas_idbf-ae-conv}
  # no perception, braking as often as each learned filter intervenes
  - {name: random-brake:idbf-member, aggregation: random-brake, rate: "match:idbf-member"}
  - {name: random-brake:idbf-average, aggregation: random-brake, rate: "match:idbf-average"}
  - {name: random-brake:cbf-majority, aggregation: random-brake, rate: "match:cbf-majority"}
  - {name: random-brake:weighted-cbf, aggregation: random-brake, rate: "match:weighted-cbf"}
  - {name: random-brake:polytope-majority, aggregation: random-brake, rate: "match:polytope-majority"}
  # no perception but learned: braking where gradient boosting on the last controls sees risk
  - {name: control-risk:idbf-average, aggregation: control-risk, rate: "match:idbf-average"}
  - {name: control-risk:polytope-majority, aggregation: control-risk, rate: "match:polytope-majority"}
