# Closed-loop evaluation of filters built from the demo pools (sweeps/demo.yaml), in highway-env.
name: demo
data: data/highway-demo
reports: reports
episodes: 6
seconds: 8
seed: 10000
scenario_types:
  ind: [highway, merge]
  ood: [two-way]
filters:
  - {name: none, aggregation: none}
  - {name: idbf-member, aggregation: member, members: [{model: idbf-ae-conv, pool: demo}]}
  - {name: idbf-average, aggregation: average, members: [{model: idbf-ae-conv, pool: demo}]}
  - name: cbf-majority
    aggregation: majority
    members: [{model: idbf-ae-conv, pool: demo}, {model: sablas-ae-conv, pool: demo}]
