"""Sensors named as the lab wrote them (SensorArray.labels): kept by checkpoints and used
by every message that names a sensor."""

import json

import pytest

from pirnet.geometry import SensorArray
from pirnet.pirnet_model import array_from_dict, array_to_dict
from pirnet.survey import SurveyMismatch, compare_surveys

ONE_BASED = tuple(str(i + 1) for i in range(4))


def test_labels_name_sensors_and_default_to_the_index():
    a = SensorArray.grid(2, 2, labels=ONE_BASED)
    assert a.label(0) == "1" and a.sensor_names == list(ONE_BASED) and a.index_of("4") == 3
    plain = SensorArray.grid(2, 2)
    assert plain.labels is None and plain.label(3) == "3"
    assert SensorArray.grid(2, 2, labels=("0", "1", "2", "3")).labels is None  # the default, not stored
    with pytest.raises(ValueError, match="no sensor '5'"):
        a.index_of(5)


@pytest.mark.parametrize("labels, what", [(("1", "2", "3"), "3 names for N=4"),
                                          (("1", "1", "2", "3"), "'1' names more than one"),
                                          (("1", " ", "2", "3"), "empty sensor name")])
def test_bad_labels_are_refused(labels, what):
    with pytest.raises(ValueError, match=what):
        SensorArray.grid(2, 2, labels=labels)


def test_a_checkpoint_keeps_the_sensor_labels():
    back = array_from_dict(json.loads(json.dumps(array_to_dict(SensorArray.grid(2, 2, labels=ONE_BASED)))))
    assert back.labels == ONE_BASED
    assert array_from_dict(array_to_dict(SensorArray.grid(2, 2))).labels is None


def test_a_survey_refusal_names_the_sensor_by_its_label():
    a = SensorArray.grid(2, 2, pitch_m=0.02, labels=ONE_BASED)
    moved = a.positions.copy()
    moved[2] += [0.008, 0.0, 0.0]  # sensor index 2, the lab's "3"
    with pytest.raises(SurveyMismatch, match=r"sensor 3 moved by 8 mm"):
        compare_surveys("m.pt", moved, None, a)
