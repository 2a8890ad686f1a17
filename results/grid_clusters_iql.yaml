# A second DUQ settings sweep (issue 5): n_clusters in {256, 1024, 4096} x two sigmoid ranges, IQL on
# hopper-medium. The first sweep (results/grid_clusters.yaml, SAC on halfcheetah) follows the paper's
# largest DUQ effect, but offline SAC learns almost nothing on our data (every SAC cell scores between -1 and 2.1), so
# its settings cannot be told apart. IQL learns on hopper (27-34 normalised), with DUQ's largest
# difference there (+7, still within the sample SDs of 3 seeds), and it runs ~12 minutes a run here, so
# this sweep says what the settings do.
# As in the first sweep, each setting has its own out_dir (a run directory names env, algorithm, reward
# and seed only; the SAC sweep's runs sit under halfcheetah/, these under hopper/), and 1024 clusters
# with [-10, 25] is results/grid_extra.yaml's IQL row, so it points at those runs and is trained once.
# Report it with --sweep results/grid_clusters_iql.yaml.
base:
  dataset: hopper-medium
  algo: iql
  duq: true
  steps: 50000
  batch_size: 256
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
