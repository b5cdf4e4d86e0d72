"""The project's file formats, each with its reader and writer side by side.

* :mod:`videomvs.formats.predictions`: ``PRED_DIR/predictions.npz``, written by ``videomvs predict`` and read by
  ``evaluate``, ``fuse``, ``video`` and ``demo``.
* :mod:`videomvs.formats.scene`: the scene layout (``images/``, ``depth/`` as uint16 millimetres, ``poses.txt``,
  ``K.txt``), written by ``convert`` and ``synth`` and read by :func:`videomvs.data.scene.load_scene`.

Importing this package is cheap (no torch).
"""
