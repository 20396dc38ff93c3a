"""Training and evaluation of RPR-Net and its peers (extra ``rpr[train]``).

- :mod:`training.train`: the triplet-loss trainer, checkpoints and resume.
- :mod:`training.evaluate`: the PointNetVLAD protocol (recall@N, recall@1%), with rotations.
- :mod:`training.baselines`: PointNetVLAD and Scan Context.
- :mod:`training.train_cli`, :mod:`training.evaluate_cli`: ``rpr-train`` and ``rpr-eval``.
"""
