# A control of IQL's DUQ row (issue 5, beyond Table 1): IQL scales its rewards by 1000 over the
# dataset's episode-return range, and a DUQ run fits that scale on its shaped reward, as a user of IQL
# would on a shaped dataset. On hopper-medium that scale is 0.73 against the original reward's 0.29,
# and a larger scale also sharpens IQL's advantage weights (its temperature acts on the scaled
# advantage), so the DUQ row's difference mixes DUQ's reweighting with a sharper IQL. These runs
# fit the scale on the original reward instead (reward_scale_on: original): DUQ's reweighting
# alone, at the original run's scale. The results page gives them their own Table 1 row,
# "DUQ, original's scale", beside grid_extra.yaml's IQL runs of both rewards.
# Run with:  torchrl-duq sweep results/grid_iql_scale.yaml
out_dir: results/runs
base:
  dataset: hopper-medium
  algo: iql
  duq: true
  reward_scale_on: original
  steps: 50000
  batch_size: 256
  eval_interval: 5000
  eval_episodes: 10
  n_clusters: 1024
  sigmoid_range: [-10.0, 25.0]
grid:
  seed: [0, 1, 2]
