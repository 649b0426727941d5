"""`calib lut`: a magnet's PIRNet-LUT (paper §II-C).

- :mod:`.build` — the entry, :func:`~calib.lut.build.build_lut`;
- :mod:`.grid` — grid files and the workspace grid; :mod:`.source` — the model or physics a
  table is built from; :mod:`.table_file` — the table file, written and read (the one reader:
  :func:`~calib.lut.table_file.read_table`); :mod:`.executors` — in process or Ray.

The entries and the query are pure computation, in :mod:`pirnet.lut`; the file layout and the
flags are documented in ``docs/lut.md``.
"""
