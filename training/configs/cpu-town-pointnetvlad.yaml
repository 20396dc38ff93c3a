# The non-invariant peer (PointNet + NetVLAD) in the same harness, with random yaw augmentation.
out_dir: runs/cpu-town-pointnetvlad
model: pointnetvlad
data:
  dir: data/town
  val_dir: data/town-val
augment:
  yaw: true
optim:
  epochs: 60
  batches_per_epoch: 25
  lr: 0.001
  lr_milestones: [40]
  margin: 0.2
  batch_size: 16
  batch_size_max: 48
  val_every: 10
  seed: 0
  max_wall_minutes: 30
