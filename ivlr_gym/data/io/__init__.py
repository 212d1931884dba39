"""Demo storage: the in-memory :class:`~ivlr_gym.data.io.demo_record.Demo` and the formats it
is read from and written to, kept apart from how demos are collected and annotated.

* :mod:`~ivlr_gym.data.io.demo_record` — :class:`Demo` and :class:`DemoFormatError`;
* :mod:`~ivlr_gym.data.io.demo` — ``read_demos``/``write_demos``: LIBERO/robomimic HDF5
  (ManiSkill3 trajectory files read-only) and, through it, LeRobotDataset folders;
* :mod:`~ivlr_gym.data.io.lerobot` — LeRobotDataset folders (v2.x and v3.0 read, v3.0 written);
* :mod:`~ivlr_gym.data.io.video` — the mp4 cameras of those folders.
"""
