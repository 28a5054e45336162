# A pre-registered confirmation, committed before it was first run: does the one learned filter
# chosen on other seeds, the majority of the demo's dh-polytope ae-conv pool, fail less often than
# braking at random at its own intervention rate?
#   chosen on seeds 20000 (40 IND episodes, among the filters of the README's exploratory table);
#   checked once on seeds 30000 (100 IND episodes): -0.09 [-0.18, -0.01], McNemar p = 0.064;
#   decided here, on seeds never driven before, by the platform's rule (the paired interval,
#   resampled by episode, excludes 0 and McNemar's exact p < 0.05). Nothing below is tuned on it.
# Run after `make demo` (about 20 min on 2 cores):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-confirm.yaml
name: confirm
data: data/highway-demo
reports: reports
episodes: 100           # per scenario type: 200 paired IND episodes per filter
seconds: 8
seed: 50000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: box             # the polytope's rows may correct the steering
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: polytope-majority, aggregation: majority, members: [{model: dh-polytope-ae-conv, pool: demo}]}
  - {name: random-brake:polytope-majority, aggregation: random-brake, rate: "match:polytope-majority"}
  - {name: control-risk:polytope-majority, aggregation: control-risk, rate: "match:polytope-majority"}
