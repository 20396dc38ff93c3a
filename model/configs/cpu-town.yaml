# RPR-Net on the simulated town, sized for a 2-core CPU (about 2 hours).
# Data: rpr-data synth --size town --out data/town --seed 1   (validation: another seed)
out_dir: runs/cpu-town
data:
  dir: data/town
  val_dir: data/town-val
network: {}            # the paper's architecture: 4096 points, 1024 seeds, K = 32, 256-d
augment:
  jitter_sigma: 0.001
  translation: 0.01
  removal_max: 0.1
  erase_probability: 0.5
optim:
  epochs: 12
  lr: 0.001
  lr_milestones: [9]
  lr_gamma: 0.1
  margin: 0.2
  batch_size: 16
  batch_size_max: 96
  batches_per_epoch: 40
  val_every: 3
  seed: 0
