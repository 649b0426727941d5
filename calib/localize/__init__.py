"""`calib localize`: every configuration (or reading) of a dataset localized by one method and
scored — the methods (:mod:`.methods`), the quality verdict of a frame (:mod:`.quality`) and the
run with its outputs (:mod:`.run`, the entry: :func:`localize`)."""

from calib.localize.methods import METHODS, NEEDS, Method, MethodError, build_method
from calib.localize.quality import (
    MAX_DISTANCE_M,
    MAX_UNEXPLAINED,
    MIN_SNR,
    QUALITY,
    QUALITY_MEANING,
    UNTRUSTED_RUN,
    flag_meanings,
    quality,
    reason_counts,
)
from calib.localize.run import (
    POSES_SCHEMA,
    SUMMARY_SCHEMA,
    Localization,
    check_request,
    latencies,
    localize,
    write_poses,
)

__all__ = ["MAX_DISTANCE_M", "MAX_UNEXPLAINED", "METHODS", "MIN_SNR", "NEEDS", "POSES_SCHEMA", "QUALITY",
           "QUALITY_MEANING", "SUMMARY_SCHEMA", "UNTRUSTED_RUN", "Localization", "Method", "MethodError",
           "build_method", "check_request", "flag_meanings", "latencies", "localize", "quality", "reason_counts", "write_poses"]
