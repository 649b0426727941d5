"""`calib track`: a stream localized frame by frame at the sensor's rate.

- :mod:`.run` — the entry: :func:`~calib.track.run.track_stream` (warm starts, the quality
  verdict, interference rejection and separation, the Kalman filter, realtime replay with its
  dropped frames) and the ``pirnet-track/1`` file (:func:`~calib.track.run.write_track`);
- :mod:`.record` — a live recording (``--bench --plan --record``): the arm drives the
  trajectory while the array streams, with :mod:`.feeds` (the clocks, the tracker's feeds);
- :mod:`.truth` — the tracker's poses on the array's clock, track length, Fréchet distance and
  the summary the command prints; :mod:`.figure` — ``--plot``.

The filter, the clock-lag estimate and blind source separation are pure computation, in
:mod:`pirnet.tracking`.
"""
