# DUQ settings sweep (issue 5): n_clusters in {256, 1024, 4096} x two sigmoid ranges, SAC on halfcheetah-medium:
# the paper's largest DUQ effect (SAC 10.96 -> 41.63 there), and the
# cheapest of the three algorithms (measured on hopper-medium beside two busy cores: SAC ~45 updates/s,
# CQL 5.6, BCQ 4.2 with d3rlpy's settings; see README.md), so the 18 runs take hours, not days.
# Each setting gets its own out_dir, since a run directory names env, algorithm, reward and seed only;
# 1024 clusters with [-10, 25] is Table 1's setting (results/grid.yaml), so it points at Table 1's runs
# and is trained once. Report it with --sweep results/grid_clusters.yaml (the grid's runs, wherever they are).
base:
  dataset: halfcheetah-medium
  algo: sac
  duq: true
  steps: 50000
  eval_interval: 5000
  eval_episodes: 10
grid:
  n_clusters: [256, 1024, 4096]
  sigmoid_range: [[-10.0, 25.0], [-25.0, 10.0]]
  seed: [0, 1, 2]
overrides:
  - {match: {n_clusters: 256, sigmoid_range: [-10.0, 25.0]}, set: {out_dir: results/clusters/k256-r-10_25}}
  - {match: {n_clusters: 1024, sigmoid_range: [-10.0, 25.0]}, set: {out_dir: results/runs}}
  - {match: {n_clusters: 4096, sigmoid_range: [-10.0, 25.0]}, set: {out_dir: results/clusters/k4096-r-10_25}}
  - {match: {n_clusters: 256, sigmoid_range: [-25.0, 10.0]}, set: {out_dir: results/clusters/k256-r-25_10}}
  - {match: {n_clusters: 1024, sigmoid_range: [-25.0, 10.0]}, set: {out_dir: results/clusters/k1024-r-25_10}}
  - {match: {n_clusters: 4096, sigmoid_range: [-25.0, 10.0]}, set: {out_dir: results/clusters/k4096-r-25_10}}
