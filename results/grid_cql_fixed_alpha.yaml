# A diagnostic of the CQL row (issue 5, beyond Table 1). The grid's CQL is d3rlpy's default, as the
# paper ran it: the conservative penalty's weight alpha' is tuned by a Lagrange rule (threshold 10)
# and, where the penalty's gap stays under the threshold, only shrinks. On halfcheetah and walker2d it
# fell to 0.01-0.2 within 50k steps and CQL scored about 0 there with either reward (as offline SAC
# does). d3rlpy's pre-2.0 D4RL script fixed alpha' at 1 instead (alpha_learning_rate=0): TorchRL's
# CQLLoss with with_lagrange=False at the grid's conservative weight (d3rlpy's 5). That script also
# used three hidden layers of 256 (d3rlpy 2.x's script tunes alpha' from e at 3e-4, with weight 10 on the
# medium-v0 datasets); these runs keep the grid's two layers and weight 5, so that alpha' is all
# that changes. They say whether that CQL
# learns on our halfcheetah and walker2d data and what DUQ does to it there.
# Cluster counts as the grid's CQL DUQ runs (Table 2). Its page is results/cql-fixed-alpha/README.md:
#   torchrl-duq sweep results/grid_cql_fixed_alpha.yaml
#   torchrl-duq report results/cql-fixed-alpha/runs --grid results/grid_cql_fixed_alpha.yaml --out results/cql-fixed-alpha
out_dir: results/cql-fixed-alpha/runs
base:
  algo: cql
  loss_kwargs: {with_lagrange: false}
  steps: 50000
  batch_size: 256
  eval_interval: 5000
  eval_episodes: 10
  sigmoid_range: [-10.0, 25.0]
grid:
  dataset: [halfcheetah-medium, walker2d-medium]
  duq: [false, true]
  seed: [0]
overrides:
  - {match: {dataset: walker2d-medium, duq: true}, set: {n_clusters: 512}}
