"""`calib lut --workers`: the shards in worker processes of this machine give the in-process
table bit for bit, a Ctrl-C during such a build leaves a partial that resumes to the same
table, and the option's values are checked before any work. The process builds are slow-marked
(each spawns two workers that import torch: ≈10–20 s); CI runs this file explicitly."""

import numpy as np
import pytest
from helpers import ctrl_c_after
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import PROCEDURES_DIR
from calib.lut.build import AUTO_WORKERS_MIN_ENTRIES, _workers, build_lut, parse_workers
from calib.lut.grid import LUTError
from calib.lut.table_file import read_table
from calib.studies.lut_benchmark import perturbed_pirnet

BENCH = load_bench(DEFAULT_BENCH)
COARSE = PROCEDURES_DIR / "lut" / "coarse.toml"


def _same(a, b):
    ta, tb = read_table(a, mmap=False), read_table(b, mmap=False)
    for k in ("dp", "q", "status"):
        np.testing.assert_array_equal(getattr(ta, k), getattr(tb, k))
    return ta


@pytest.mark.slow
def test_worker_processes_build_the_in_process_table(tmp_path):
    m = perturbed_pirnet(BENCH.array, BENCH.magnet, small=True)
    a = build_lut(m, None, COARSE, tmp_path / "in.h5")
    seen = []
    b = build_lut(m, None, COARSE, tmp_path / "w.h5", workers=2, progress=lambda d, n: seen.append(d))
    assert a.executor == "in-process" and b.executor == "2 worker processes"
    assert b.shards_computed == 15 and seen[-1] == 1500
    t = _same(a.out, b.out)
    assert np.abs(t.dp).max() > 1e-4  # a real correction, not an empty table
    import h5py

    with h5py.File(b.out) as f:
        assert f.attrs["executor"] == "2 worker processes"


@pytest.mark.slow
def test_an_interrupted_worker_build_resumes_to_the_same_table(tmp_path):
    m = perturbed_pirnet(BENCH.array, BENCH.magnet, small=True)
    ref = build_lut(m, None, COARSE, tmp_path / "ref.h5")
    out = tmp_path / "t.h5"

    with pytest.raises(KeyboardInterrupt):
        build_lut(m, None, COARSE, out, workers=2, progress=ctrl_c_after(500))
    assert not out.exists() and (tmp_path / "t.h5.partial").exists()
    b = build_lut(m, None, COARSE, out, resume=True, workers=2)
    assert b.shards_resumed >= 5 and b.shards_resumed + b.shards_computed == 15
    _same(ref.out, b.out)


def test_workers_values_are_checked_before_any_work(tmp_path):
    assert parse_workers("auto") == "auto" and parse_workers(" 3 ") == 3
    for bad in ("0", "-1", "1.5", "nan", "99999999999999999999", "two", "65"):
        with pytest.raises(LUTError, match="--workers"):
            parse_workers(bad)
    assert _workers("auto", AUTO_WORKERS_MIN_ENTRIES - 1) == 1  # a small table stays in this process
    assert _workers("auto", AUTO_WORKERS_MIN_ENTRIES) >= 1 and _workers(3, 10) == 3
    with pytest.raises(LUTError, match="--ray .* --workers"):
        build_lut(None, None, COARSE, tmp_path / "t.h5", ray="auto", workers=2)
    r = CliRunner().invoke(app, ["lut", "--physics", "nowhere.json", "--grid", str(COARSE),
                                 "--out", str(tmp_path / "t.h5"), "--workers", "0"])
    assert r.exit_code == 2 and "--workers 0: give a whole number from 1 to 64" in r.output
    assert not list(tmp_path.iterdir())  # nothing written
