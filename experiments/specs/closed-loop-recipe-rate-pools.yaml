# A pre-registered test, committed before it was first run (issue 34, item 5): the sixth test's
# design (closed-loop-confirm-rate-pools.yaml: four every-frame polytope pools, each braking at
# the margin that flags 0.10 of its own training frames, margin: rate:0.1) rerun on the members
# of the platform's recipe (polytope-every-frame-recipe.yaml), beside the old recipe's pools on
# the same episodes. All eight pools are trained afresh on the machine that runs this, from a
# fresh clone's `make demo`; the seeds (130000) were never driven before.
#
# The claim, decided on 200 paired IND episodes:
#   pooled over the four recipe pools (per episode, the difference averaged over the pools,
#   resampled by episode), the recipe filter fails less often than no filter: its interval
#   lies below 0 and the sign-flip p < 0.05. The sixth test measured -0.123 [-0.169, -0.083]
#   for the old recipe on 300 episodes (an AVX2 rerun): a per-episode spread of about 0.38, so
#   200 episodes detect about 0.075 (alpha 0.05, power 0.8), and a true gap of 0.12 is found
#   with about 99 % power.
# Reported as estimates, not claims (the same rerun's spread against random braking, about
# 0.34, gives 200 episodes a detectable difference of about 0.07, and the gaps expected are
# 0.00-0.03): the pooled gap of each recipe to random braking at each pool's own rate on each
# split, the recipe's failures against the old recipe's (paired by episode), and each against
# the brake-only oracle. The powered test of the gap to random braking needs about 2,260
# episodes for 2 points (issue 34): not run here.
#
# Make the pools first (about a minute each on 2 cores):
#   lit-safety sweep run experiments/specs/polytope-every-frame.yaml
#   lit-safety sweep run experiments/specs/polytope-every-frame-recipe.yaml
#   for s in 1 2 3; do
#     lit-safety sweep run experiments/specs/polytope-every-frame.yaml --seed $s
#     lit-safety sweep run experiments/specs/polytope-every-frame-recipe.yaml --seed $s
#   done
#   lit-safety closed-loop --filter experiments/specs/closed-loop-recipe-rate-pools.yaml
name: recipe-rate-pools
data: data/highway-demo
reports: reports
episodes: 100           # per scenario type: 200 paired IND episodes per filter and pool
seconds: 8
seed: 130000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: oracle-brake, aggregation: oracle-brake}
  - name: recipe@rate0.1
    aggregation: majority
    correction: brake
    margin: rate:0.1
    members: [{model: dh-polytope-ae-conv}]
    pools: [every-recipe, every-recipe-s1, every-recipe-s2, every-recipe-s3]
  - {name: random-brake:recipe, aggregation: random-brake, rate: "match:recipe@rate0.1"}
  - name: old@rate0.1
    aggregation: majority
    correction: brake
    margin: rate:0.1
    members: [{model: dh-polytope-ae-conv}]
    pools: [every, every-s1, every-s2, every-s3]
  - {name: random-brake:old, aggregation: random-brake, rate: "match:old@rate0.1"}
