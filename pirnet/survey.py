"""One array, several surveys: how far a survey of the sensors may move before it is another array.

A flexible patch, or any array taken off the bench and put back, is surveyed again for each
run: the sensors are the same chips, in the same order, but each sits a little elsewhere and
turns a little. What was learnt about the sensors themselves (gains, misalignments, offsets —
and a PIRNet residual, which lives per sensor in its own axes) carries to the new survey by
sensor index; what was a correction *of* a survey (sensor positions, the array's pose, a
field source fixed in that survey's frame) does not. A model (a diagnosed physics, a
checkpoint, a lookup table) and a run are of the same array when they have the same sensor
count and grid and:

- their surveys agree to float noise (:data:`SAME_SURVEY_M`, :data:`SAME_SURVEY_RAD`): the
  same survey; or
- no sensor moved further than a quarter of the smallest distance between two sensors (so
  each sensor is still nearest its old place and the indices still name the same chips) nor
  turned by more than 10° (:func:`resurvey_tolerance`; ``max_move_m`` / ``max_turn_deg``
  override them, the commands' ``--max-survey-move-mm``): a re-survey; or
- both name the same ``array_id`` and no tolerance was given: the user says it is one array,
  whatever moved (a note says it moved more than a re-survey usually does). A tolerance
  given explicitly is kept whatever the ids say.

Anything else is another array, refused with how far which sensor moved
(:class:`SurveyMismatch`). This is the one rule: ``calib localize --physics``, the fine-tuned
checkpoints and the lookup tables all go through :func:`compare_surveys`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import SensorArray
from .pose import rotation_angle

#: a survey this close to another is that survey (float noise of a file)
SAME_SURVEY_M, SAME_SURVEY_RAD = 1e-6, 1e-6
#: a re-survey of one array moves no sensor by more than this fraction of the smallest
#: distance between two of its sensors, nor turns one by more than this angle
RESURVEY_FRACTION_OF_SPACING, RESURVEY_MAX_TURN_DEG = 0.25, 10.0
RESURVEY_SINGLE_SENSOR_M = 0.005  # an array of one sensor has no spacing


class SurveyMismatch(ValueError):
    """Two surveys that are not of one array: ``"<name>: of another sensor array: <detail>"``."""

    def __init__(self, name: str, detail: str) -> None:
        super().__init__(f"{name}: of another sensor array ({detail})")
        self.detail = detail


@dataclass(frozen=True)
class SurveyChange:
    """How a survey differs from another of the same sensors."""

    move_m: float  # the largest displacement of a sensor
    move_sensor: int  # which sensor (0-based)
    turn_rad: float  # the largest turn of a sensor's axes
    turn_sensor: int
    max_move_m: float  # the tolerance of a re-survey
    max_turn_deg: float
    same_id: bool  # both name one array_id
    move_label: str = ""  # the sensors as the user names them (SensorArray.label)
    turn_label: str = ""

    @property
    def same(self) -> bool:
        """The same survey (float noise)."""
        return self.move_m <= SAME_SURVEY_M and self.turn_rad <= SAME_SURVEY_RAD

    @property
    def within(self) -> bool:
        """Within the re-survey tolerance."""
        return self.move_m <= self.max_move_m and math.degrees(self.turn_rad) <= self.max_turn_deg

    def describe(self) -> str:
        return (f"sensor {self.move_label or self.move_sensor} moved by {self.move_m * 1e3:.3g} mm, "
                f"sensor {self.turn_label or self.turn_sensor} turned by {math.degrees(self.turn_rad):.2g}°")

    def tolerance(self) -> str:
        return f"{self.max_move_m * 1e3:.3g} mm, {self.max_turn_deg:g}°"


def resurvey_tolerance(positions: np.ndarray) -> float:
    """The largest move (m) of a sensor in a re-survey of the array whose sensors are at
    ``positions`` (N, 3): a quarter of the smallest distance between two of them."""
    positions = np.asarray(positions, float)
    if positions.shape[0] < 2:
        return RESURVEY_SINGLE_SENSOR_M
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    return RESURVEY_FRACTION_OF_SPACING * float(np.min(d[~np.eye(len(d), dtype=bool)]))


def survey_change(positions: np.ndarray, rotations: np.ndarray | None, array: SensorArray, *,
                  max_move_m: float | None = None, max_turn_deg: float | None = None,
                  id_old: str | None = None, id_new: str | None = None) -> SurveyChange:
    """How ``array``'s survey differs from the old one (``positions`` (N, 3), ``rotations``
    (N, 3, 3) or None for the identity) of the same N sensors."""
    pos = np.asarray(positions, float)
    dist = np.linalg.norm(pos - array.positions, axis=1)
    old = np.broadcast_to(np.eye(3), (array.n, 3, 3)) if rotations is None else np.asarray(rotations, float)
    turn = rotation_angle(np.einsum("nji,njk->nik", old, array.rotation_stack))  # R_oldᵀ R_new
    i, j = int(np.argmax(dist)), int(np.argmax(turn))
    return SurveyChange(float(dist[i]), i, float(turn[j]), j,
                        resurvey_tolerance(pos) if max_move_m is None else float(max_move_m),
                        RESURVEY_MAX_TURN_DEG if max_turn_deg is None else float(max_turn_deg),
                        bool(id_old and id_new and id_old == id_new), array.label(i), array.label(j))


def compare_surveys(name: str, positions: np.ndarray, rotations: np.ndarray | None, array: SensorArray, *,
                    what: str = "this data", id_old: str | None = None, id_new: str | None = None,
                    max_move_m: float | None = None, max_turn_deg: float | None = None,
                    option: str = "--max-survey-move-mm") -> tuple[SurveyChange, list[str]]:
    """The rule of this module: the change and the notes to tell the user, or
    :class:`SurveyMismatch` (one line naming ``name``, the sensor, how far and the option that
    sets the tolerance) for another array. The caller has checked the sensor count."""
    if id_old and id_new and id_old != id_new:
        raise SurveyMismatch(name, f"array_id {id_old!r}, {what}'s is {id_new!r}")
    ch = survey_change(positions, rotations, array, max_move_m=max_move_m, max_turn_deg=max_turn_deg,
                       id_old=id_old, id_new=id_new)
    notes: list[str] = []
    if ch.same or ch.within:
        return ch, notes
    if not ch.same_id or max_move_m is not None:
        raise SurveyMismatch(name, f"{ch.describe()} from {what}'s survey, more than a re-survey of one "
                                   f"array: {ch.tolerance()}; {option} sets the move; name the same array_id "
                                   f"in both if it is one array")
    notes.append(f"{name}: array_id {id_new!r} matches but {ch.describe()}, more than a re-survey usually "
                 f"does ({ch.tolerance()}): check that the id names one array")
    return ch, notes


__all__ = ["SAME_SURVEY_M", "SAME_SURVEY_RAD", "RESURVEY_FRACTION_OF_SPACING", "RESURVEY_MAX_TURN_DEG",
           "SurveyChange", "SurveyMismatch", "compare_surveys", "resurvey_tolerance", "survey_change"]
