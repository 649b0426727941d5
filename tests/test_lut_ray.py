"""The Ray executor of `calib lut`: shards as Ray tasks on a local Ray instance started here,
the model rebuilt in each worker, the table identical to the in-process one. Skipped when
Ray is not installed. Marked slow (≈15 s, most of it starting Ray and its workers): CI
installs the `cluster` extra and runs this file explicitly (.ci/run)."""

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[cluster]')")

from helpers import ctrl_c_after  # noqa: E402

from calib.config.bench import DEFAULT_BENCH, load_bench  # noqa: E402
from calib.config.loader import PROCEDURES_DIR  # noqa: E402
from calib.lut.build import build_lut  # noqa: E402
from calib.lut.table_file import read_table  # noqa: E402
from calib.studies.lut_benchmark import gain_physics, perturbed_pirnet  # noqa: E402

pytestmark = pytest.mark.slow
BENCH = load_bench(DEFAULT_BENCH)
COARSE = PROCEDURES_DIR / "lut" / "coarse.toml"


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning", log_to_driver=False)
    yield
    ray.shutdown()


def tables_equal(a, b):
    ta, tb = read_table(a, mmap=False), read_table(b, mmap=False)
    for k in ("dp", "q", "status"):
        np.testing.assert_array_equal(getattr(ta, k), getattr(tb, k))
    return ta


def test_ray_builds_the_same_table_as_in_process(local_ray, tmp_path):
    m = perturbed_pirnet(BENCH.array, BENCH.magnet, small=True)
    a = build_lut(m, None, COARSE, tmp_path / "in.h5")
    seen = []
    b = build_lut(m, None, COARSE, tmp_path / "ray.h5", ray="auto", progress=lambda d, n: seen.append(d))
    assert b.executor == "ray (auto)" and b.shards_computed == 15 and seen[-1] == 1500
    t = tables_equal(a.out, b.out)
    assert np.abs(t.dp).max() > 1e-4  # a real correction, not an empty table
    assert ray.is_initialized()  # a Ray the caller started is left running


def test_ray_resumes_an_in_process_partial_build(local_ray, tmp_path):
    phys = gain_physics(BENCH.array, BENCH.magnet)
    ref = build_lut(None, phys, COARSE, tmp_path / "ref.h5")
    out = tmp_path / "t.h5"

    with pytest.raises(KeyboardInterrupt):
        build_lut(None, phys, COARSE, out, progress=ctrl_c_after(500))
    b = build_lut(None, phys, COARSE, out, resume=True, ray="auto")
    assert b.shards_resumed == 5 and b.shards_computed == 10
    tables_equal(ref.out, b.out)
