# The paper's baseline setting: Oxford training runs, 40 epochs (a GPU is advised).
# data.dir: the benchmark's oxford/ folder with its training submaps.
out_dir: runs/oxford-baseline
data:
  sets: training_baseline
  dir: benchmark_datasets   # the root holding oxford/ (and inhouse_datasets/); `rpr-data sets` it first
network: {n_points: 4096, n_seeds: 1024, k: 32}
optim:
  epochs: 40
  lr: 0.001
  lr_milestones: [30]
  lr_gamma: 0.1
  margin: 0.2
  batch_size: 16
  batch_size_max: 96
  val_every: 5
  workers: 4
