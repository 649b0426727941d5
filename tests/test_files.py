"""calib.data.files: atomic publication, no silent overwrite, strict JSON, hashes."""

import hashlib
import json
import os
import stat

import numpy as np
import pytest

from calib.data.files import OutputError, atomic_path, check_output, json_safe, sha256_file, write_json, write_text


def test_atomic_path_publishes_only_a_finished_file(tmp_path):
    out = tmp_path / "a.txt"
    out.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("crash while writing")
    assert out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temp file left behind


def test_no_overwrite_refuses_an_existing_file_and_keeps_it(tmp_path):
    out = tmp_path / "a.json"
    write_json(out, {"a": 1})
    with pytest.raises(OutputError, match="file exists"):
        write_json(out, {"a": 2}, overwrite=False)
    assert json.loads(out.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
    write_json(out, {"a": 3}, overwrite=True)
    assert json.loads(out.read_text()) == {"a": 3}


def test_written_files_get_the_usual_permissions(tmp_path):
    out = tmp_path / "p.txt"
    write_text(out, "x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~umask


def test_json_is_strict_numpy_and_nonfinite_handled(tmp_path):
    out = tmp_path / "j.json"
    write_json(out, {"f": np.float32(1.5), "i": np.int64(3), "b": np.bool_(True),
                     "arr": np.array([1.0, np.nan]), "inf": float("inf"), "t": (1, 2), 4: "k"})
    text = out.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"f": 1.5, "i": 3, "b": True, "arr": [1.0, None], "inf": None,
                                "t": [1, 2], "4": "k"}
    assert json_safe(np.array([[1, 2]])) == [[1, 2]]


def test_check_output_names_the_option_and_the_problem(tmp_path):
    (tmp_path / "x.h5").write_bytes(b"")
    with pytest.raises(OutputError, match=r"^--out .*x.h5: file exists; pass --overwrite"):
        check_output(tmp_path / "x.h5", option="--out")
    assert check_output(tmp_path / "x.h5", overwrite=True) == tmp_path / "x.h5"
    with pytest.raises(OutputError, match="does not exist"):
        check_output(tmp_path / "missing" / "y.h5")
    with pytest.raises(OutputError, match="is a folder"):
        check_output(tmp_path)


def test_sha256_file_matches_hashlib(tmp_path):
    data = os.urandom(3 << 20)
    (tmp_path / "b").write_bytes(data)
    assert sha256_file(tmp_path / "b") == hashlib.sha256(data).hexdigest()
