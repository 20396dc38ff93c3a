# The paper's refined setting: Oxford + in-house (U.S., R.A.) training runs, 80 epochs.
out_dir: runs/oxford-refined
data:
  sets: training_refined
  dir: benchmark_datasets   # the root holding oxford/ (and inhouse_datasets/); `rpr-data sets` it first
network: {n_points: 4096, n_seeds: 1024, k: 32}
optim:
  epochs: 80
  lr: 0.001
  lr_milestones: [60]
  lr_gamma: 0.1
  margin: 0.2
  batch_size: 16
  batch_size_max: 96
  val_every: 5
  workers: 4
