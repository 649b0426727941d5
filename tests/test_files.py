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


def test_is_hdf5_reads_the_whole_signature_where_the_format_puts_it(tmp_path):
    """HDF5's 8-byte signature at offset 0 or after a user block (512, 1024, 2048 … bytes);
    a file sharing only its first byte or bytes (a PNG starts with 0x89 too) is not HDF5."""
    import h5py

    from calib.data.files import HDF5_SIGNATURE, is_hdf5, path_kind

    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as h:
        h.attrs["schema"] = "pirnet-calib/1"
    for ub in (512, 2048):  # a user block before the superblock, as the spec allows
        blocked = tmp_path / f"userblock{ub}.h5"
        with h5py.File(blocked, "w", userblock_size=ub) as h:
            h.attrs["schema"] = "pirnet-lut/1"
        assert blocked.read_bytes()[:8] != HDF5_SIGNATURE
        assert is_hdf5(blocked)
        assert path_kind(blocked) == "an HDF5 file (schema pirnet-lut/1)"
    assert is_hdf5(plain)
    png = tmp_path / "figure.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(600))
    near = tmp_path / "near.h5"
    near.write_bytes(HDF5_SIGNATURE[:7] + b"X" + bytes(600))
    off = tmp_path / "offset.h5"  # the signature, but at an offset the format does not allow
    off.write_bytes(bytes(100) + HDF5_SIGNATURE + bytes(600))
    for f in (png, near, off):
        assert not is_hdf5(f), f
        assert not path_kind(f).startswith("an HDF5 file"), f
