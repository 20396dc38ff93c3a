# RPR-Net fine-tuned on raw single scans (issue 11), sized for a 2-core CPU.
# Data: five simulated towns of seeds 21-25 (classic, downtown, suburb, industrial, campus), six
# sensor profiles and a handheld mount, scans every 3 m; validation: a town of seed 7. The test
# town (seed 11) is seen by neither. Commands (about 20 minutes on 2 cores):
#   rpr-data synth --size small --seed 21 --kind classic --sensor hdl64e,livox --scan-spacing 3 --out data/t21
#   rpr-data synth --size small --seed 22 --kind downtown --sensor vlp16,os1-128 --scan-spacing 3 --out data/t22
#   rpr-data synth --size small --seed 23 --kind suburb --sensor hdl32e,os0-64,os0-64:handheld --scan-spacing 3 --out data/t23
#   rpr-data synth --size small --seed 24 --kind industrial --sensor hdl64e,livox,vlp16 --scan-spacing 3 --out data/t24
#   rpr-data synth --size small --seed 25 --kind campus --sensor os1-128,livox,hdl64e --scan-spacing 3 --out data/t25
#   rpr-data synth --size small --seed 7 --kind classic --sensor hdl64e,livox,vlp16,os1-128 --scan-spacing 4 --out data/v7
#   rpr-train scanset data/t21 data/t22 data/t23 data/t24 data/t25 --out data/scans --variants 2 --max-per-run 60 --workers 2
#   rpr-train scanset data/v7 --out data/scans-val --variants 2 --max-per-run 25 --workers 2
out_dir: runs/cpu-scans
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
  epochs: 40
  batches_per_epoch: 25
  lr: 0.0003
  lr_milestones: [30]
  margin: 0.2
  batch_size: 16
  batch_size_max: 16          # a fixed batch: steps stay comparable on a shared machine
  val_every: 2
  seed: 0
  threads: 1                  # one intra-op thread: 2 threads spend half their time waiting on a shared machine
  max_wall_minutes: 70
