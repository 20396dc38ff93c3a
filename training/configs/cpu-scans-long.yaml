# RPR-Net fine-tuned on raw single scans, a longer run than cpu-scans.yaml (issue 11 item 3):
# the same data and recipe, with a learning-rate decay and a wall budget. Sized for a 2-core CPU
# with one torch thread. The data are cpu-scans.yaml's (its header has the commands that make
# data/scans and data/scans-val); elsewhere, point at them with
#   rpr-train --config training/configs/cpu-scans-long.yaml --set data.dir=DIR --set data.val_dir=DIR
# An epoch is 25 steps of 16 clouds (400 cloud passes; ~55 s at the 7-8 clouds/s one quiet core
# gives, 2-3 min under load). The schedule fits 80 epochs (32,000 cloud passes) into the budget
# at ~6 clouds/s; on a slower machine the budget, not `epochs`, ends the run, after the first
# decay down to ~3.5 clouds/s. It checkpoints (last.pt), so `--resume` continues where it stopped.
# Status: one run, 2026-12-18, reached epoch ~52 (triplet loss 0.16-0.17, 4-8 clouds/s at load
# 3-6) when its machine was reset; its checkpoints were lost and it was never evaluated.
# 2026-12-22, on a machine giving 2-3.6 clouds/s: run with --set optim.epochs=28 --set
# "optim.lr_milestones=[18,24]" --set optim.val_every=7 --set optim.max_wall_minutes=92, so that
# the decays happen within the budget; 75 min, measured in model/weights/MODEL_CARD.md (third
# run): no better than the packaged weights, not shipped.
out_dir: runs/cpu-scans-long
model: rprnet
data:
  dir: data/scans
  val_dir: data/scans-val
  kind: scans
  pos_radius: 3.0             # the same place at any heading, from any sensor
  neg_radius: 20.0
network: {}                   # the paper's architecture, as the shipped weights
augment:
  jitter_sigma: 0.001         # millimetres: the cached neighbourhoods stay valid
  jitter_clip: 0.002
  translation: 0.01
optim:
  init_weights: model/weights/rprnet.pt   # fine-tune the submap weights
  epochs: 80
  batches_per_epoch: 25
  lr: 0.0003
  lr_milestones: [40, 60]     # 3e-4, then 3e-5 from epoch 41, 3e-6 from epoch 61
  lr_gamma: 0.1
  margin: 0.2
  batch_size: 16
  batch_size_max: 16          # a fixed batch: steps stay comparable on a shared machine
  val_every: 10               # ~40-60 s per validation (474 scans); 8 of them in 80 epochs
  seed: 0
  threads: 1                  # one intra-op thread: the other core is someone else's
  max_wall_minutes: 97        # a session's machine is reset at its end: the run must end (last.pt) within it
