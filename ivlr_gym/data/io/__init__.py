"""Demo storage: the in-memory :class:`~ivlr_gym.data.io.demo_record.Demo` and the formats it
is read from and written to, kept apart from how demos are collected and annotated.

* :mod:`~ivlr_gym.data.io.demo_record` — :class:`Demo` and :class:`DemoFormatError`;
* :mod:`~ivlr_gym.data.io.demo` — ``read_demos``, ``demo_ids``, ... for any demo source, and
  ``write_demos``;
* :mod:`~ivlr_gym.data.io.formats` — the format registry: how each format recognises a path,
  its readers and its writer;
* :mod:`~ivlr_gym.data.io.hdf5` — LIBERO/robomimic HDF5 files (ManiSkill3 trajectory files
  read-only);
* :mod:`~ivlr_gym.data.io.lerobot` — LeRobotDataset folders (v2.x and v3.0 read, v3.0 written);
* :mod:`~ivlr_gym.data.io.video` — the mp4 cameras of those folders.
"""
