# The paper's Table 1 on our medium datasets (issue 5): 4 envs x 3 algorithms x {original, DUQ} x 3 seeds.
# Run with:  torchrl-duq sweep results/grid.yaml            (or --backend ray on a cluster)
# Cluster counts and the sigmoid range per run are the paper's Table 2 (the legend notes of its
# figures disagree with it: Figure 6 gives ant BCQ 2048 clusters where Table 2 gives 1024, Figure 4
# halfcheetah BCQ 1024 where Table 2 gives 2048; Table 2 is followed here).
out_dir: results/runs
base:
  steps: 50000          # the same budget for every run (12.8 epochs; the paper: 400 epochs of 1M, SAC and ant's DUQ rows 250)
  batch_size: 256
  eval_interval: 5000
  eval_episodes: 10
  sigmoid_range: [-10.0, 25.0]
grid:
  dataset: [hopper-medium, halfcheetah-medium, walker2d-medium, ant-medium]
  algo: [cql, bcq, sac]
  duq: [false, true]
  seed: [0, 1, 2]
overrides:
  - {match: {dataset: halfcheetah-medium, algo: bcq, duq: true}, set: {n_clusters: 2048}}
  - {match: {dataset: walker2d-medium, algo: cql, duq: true}, set: {n_clusters: 512}}
  - {match: {dataset: walker2d-medium, algo: bcq, duq: true}, set: {n_clusters: 2048}}
  - {match: {dataset: ant-medium, algo: cql, duq: true}, set: {n_clusters: 4096}}
