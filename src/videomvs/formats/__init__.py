"""The project's file formats, each with its reader and writer side by side.

* :mod:`videomvs.formats.predictions`: ``PRED_DIR/predictions.npz``, written by ``videomvs predict`` and read by
  ``evaluate``, ``fuse``, ``video`` and ``demo``.
* :mod:`videomvs.formats.scene`: the scene layout (``images/``, ``depth/`` as uint16 millimetres, ``poses.txt``,
  ``K.txt``), written by ``convert`` and ``synth`` and read by :func:`videomvs.data.scene.load_scene`.
* :mod:`videomvs.formats.index_files`: the official keyframe index files (``indices/keyframe+DATASET+SCENE+nmeas+N``,
  ``REF M1 M2 …`` / ``TRACKING LOST`` lines), written by ``videomvs keyframes`` and the suite's every-K selection and
  read by ``predict --keyframes`` and ``evaluate-suite``.
* :mod:`videomvs.formats.weights`: the ``.safetensors`` weights file's metadata (``format``, ``network``, ``arch``,
  ``provenance``), written by :func:`videomvs.weights.save_weights` and read by
  :func:`~videomvs.formats.weights.read_metadata` (behind ``load_weights`` and ``resolve_weights``).

Importing this package is cheap (no torch).
"""
