"""``wmmd view``: a live view of one robot or a fleet in a web browser, on Rerun.

Its own process, subscribed to the telemetry (or playing a recording of ``wmmd record``):
the robot in 3D from the MJCF's geometry, posed from the measured joints and the odometry,
the reference as a ghost, the traced paths, time series, events. :mod:`wmmd.view.scene` and
:mod:`wmmd.view.frames` are pure (MuJoCo, numpy); only :mod:`wmmd.view.page` and the
command in :mod:`wmmd.view.cli` import Rerun (the ``view`` extra).
"""
