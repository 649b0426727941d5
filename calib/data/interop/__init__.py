"""Other labs' recordings into ``pirnet-calib/1`` and back out (``calib import`` / ``calib export``).

* :mod:`calib.data.interop.units` — unit names and exact power-of-ten conversion;
* :mod:`calib.data.interop.tables` — CSV/TSV and MATLAB ``.mat`` (v5, v7.3; MATLAB tables,
  timetables and strings through mat-io) into named columns or whole arrays;
* :mod:`calib.data.interop.specs` — the parts of a validated mapping
  (:class:`~calib.data.interop.specs.Mapping` and its tables, one dataclass each);
* :mod:`calib.data.interop.mapping` — the mapping TOML (``procedures/import/*.toml``) parsed
  into a :class:`~calib.data.interop.specs.Mapping` (:func:`~calib.data.interop.mapping.load_mapping`),
  with :mod:`calib.data.interop.mapping_keys` (the small readers of its keys) and
  :mod:`calib.data.interop.mapping_sensors` (its ``[sensors]`` table);
* :mod:`calib.data.interop.orient` — orientation conventions (axis, rotation vector,
  quaternions, rotation matrices) to magnetization axes and sensor rotations;
* :mod:`calib.data.interop.grouping` — long and wide rows into frames, frames into
  configurations and background captures;
* :mod:`calib.data.interop.runs` — a table (or a ``.mat`` file's arrays) into a run;
* :mod:`calib.data.interop.extras` — the project's own per-configuration datasets
  (``[configs.extras]``) from table columns or variables;
* :mod:`calib.data.interop.build` — units, frames and checks into a
  :class:`~calib.data.dataset.Dataset`.

The entry points are :func:`calib.data.importer.import_table` and
:func:`calib.data.exporter.export_dataset`; ``docs/import-export.md`` describes the mapping.
"""
