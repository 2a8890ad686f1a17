# Which state's weight (issue 5, beyond Table 1): the paper's Eq. 7 weighs a transition by its next
# state s', its Algorithm 2 and Section 4.3 by its state s. Every other DUQ run here weighs s'; these
# weigh s (weight_on: current), with TD3+BC, the cheapest of our algorithms that learns on these
# datasets (~10 minutes a run), beside grid_extra.yaml's TD3+BC runs of both rewards. The results page
# gives them their own Table 1 row, "DUQ W(s)".
# Run with:  torchrl-duq sweep results/grid_weight_on.yaml
out_dir: results/runs
base:
  algo: td3bc
  duq: true
  weight_on: current
  steps: 50000
  batch_size: 256
  eval_interval: 5000
  eval_episodes: 10
  n_clusters: 1024
  sigmoid_range: [-10.0, 25.0]
grid:
  dataset: [hopper-medium, halfcheetah-medium, walker2d-medium, ant-medium]
  seed: [0, 1, 2]
