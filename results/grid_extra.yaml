# Issue 5's extra rows: IQL and TD3+BC, not in the paper, on the same medium datasets, budget and
# evaluation as results/grid.yaml, each with its own paper's settings and data preprocessing
# (IQL: expectile 0.7, temperature 3, rewards x 1000 / the dataset's return range after DUQ, on
# ant too, as d3rlpy's IQL reproduction does (IQL's own code scales its three tasks only);
# TD3+BC: alpha 2.5, standardised states). The paper gives no cluster count for them: DUQ runs
# use the default 1024 clusters and Table 2's range [-10, 25].
# Run with:  torchrl-duq sweep results/grid_extra.yaml
out_dir: results/runs
base:
  steps: 50000
  batch_size: 256
  eval_interval: 5000
  eval_episodes: 10
  n_clusters: 1024
  sigmoid_range: [-10.0, 25.0]
grid:
  dataset: [hopper-medium, halfcheetah-medium, walker2d-medium, ant-medium]
  algo: [iql, td3bc]
  duq: [false, true]
  seed: [0, 1, 2]
