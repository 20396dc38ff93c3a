# RPR-Net on the simulated town, sized for a 2-core CPU (a wall-clock budget of 75 minutes).
# Data: rpr-data synth --size town --seed 1 --out data/town && rpr-data sets data/town
#       rpr-data synth --size small --seed 7 --runs 4 --out data/town-val && rpr-data sets data/town-val
out_dir: runs/cpu-town
model: rprnet
data:
  dir: data/town
  val_dir: data/town-val      # another seed: a town training never sees
network: {}                   # the paper's architecture: 4096 points, 1024 seeds, K = 32, 256-d
augment:
  jitter_sigma: 0.001
  translation: 0.01
  removal_max: 0.1
  erase_probability: 0.5
optim:
  epochs: 30
  batches_per_epoch: 25
  lr: 0.001
  lr_milestones: [20]
  lr_gamma: 0.1
  margin: 0.2
  batch_size: 16
  batch_size_max: 48          # the paper grows to 96; on 2 cores a 96-cloud step takes minutes
  val_every: 6
  seed: 0
  max_wall_minutes: 75
