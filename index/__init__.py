"""The map index: FAISS descriptors with SQLite pose metadata and a checksummed manifest.

- ``index.store.MapIndex``: open an index read-only, search descriptors, fetch poses.
- ``index.build``: ``build_index``, ``add_to_index``, ``remove_from_index``.
- ``index.sources``: the MAP_DIR layouts (submaps, a folder with poses.csv, KITTI).
- ``index.cli``: the ``rpr-index`` command.
"""
