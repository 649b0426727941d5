"""Issue 26, the review's leftovers: the output lock held by the kernel, the view of a resumed
collection, the view's burst mean under the saturation rule, the park pose against the
envelope, the view and rollback as library calls, the HDF5 signature where the format puts it
— each asserting the exit code, the message and what is on disk afterwards."""

from typer.testing import CliRunner

from calib.cli import app

runner = CliRunner()


def _text(res) -> str:
    return " ".join(res.output.split())


def test_simulate_refuses_a_stream_beyond_the_sensor_rate_before_making_a_folder(tmp_path):
    """A trajectory the simulated bench cannot record (a StreamError) is an input: one line,
    exit 2, said before --out's folder is made (nothing made, nothing to take back)."""
    fast = tmp_path / "fast.toml"
    fast.write_text("""[trajectory]
kind = "circle"
duration_s = 1.0
sensor_rate_hz = 400.0
ramp_s = 0.2
[trajectory.circle]
centre_m = [0.0, 0.0, 0.10]
radius_m = 0.03
turns = 0.5
[trajectory.axis]
law = "tangent"
""")
    res = runner.invoke(app, ["simulate", "--plan", str(fast), "--out", str(tmp_path / "new" / "s.h5")])
    assert res.exit_code == 2, res.output
    assert "trajectory.sensor_rate_hz: 400 Hz is beyond the QMC5883L" in _text(res)
    assert "made the folder" not in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fast.toml"]
