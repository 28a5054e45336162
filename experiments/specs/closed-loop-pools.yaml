# Is a closed-loop result the recipe's, or one training's? The demo's polytope majority over four
# pools of the same sweep, trained with different seeds, each against random braking at its own
# rate, and pooled over the pools (a sign-flip test on the per-episode differences). Make the
# three other pools first, each a replicate of the demo sweep (about 4.5 min each on 2 cores):
#   for s in 1 2 3; do lit-safety sweep run sweeps/demo.yaml --seed $s; done
#   lit-safety closed-loop --filter experiments/specs/closed-loop-pools.yaml
name: pools
data: data/highway-demo
reports: reports
episodes: 50            # per scenario type: 100 paired IND episodes per filter and pool
seconds: 8
seed: 20000             # the exploratory seeds (README), not the pre-registered test's
workers: 2
stall_fraction: 0.5
fallback: brake
metric: box
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - name: polytope-majority
    aggregation: majority
    members: [{model: dh-polytope-ae-conv}]
    pools: [demo, demo-s1, demo-s2, demo-s3]
  - {name: random-brake, aggregation: random-brake, rate: "match:polytope-majority"}
