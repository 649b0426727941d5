"""The few-shot study's generated Markdown: its numbers come from the run, and only its
own section of the results file is rewritten."""

from dataclasses import asdict

import pytest

from calib.studies.few_shot import MARK_BEGIN, MARK_END, StudySettings, markdown, write_section


def errors(mm: float, deg: float) -> dict:
    return {"pos_err_mm": {"mean": mm, "std": mm / 2, "median": mm, "p95": 2 * mm},
            "ori_err_deg": {"mean": deg, "std": deg / 2, "median": deg, "p95": 2 * deg}}


def row(fraction: float, n_train: int, n_val: int) -> dict:
    return {**errors(0.7, 0.9), "fraction": fraction, "n_train": n_train, "n_val": n_val,
            "field_rms_uT_before": 3.5, "field_rms_uT_after": 0.5, "finetune_s": 11.0, "train_s": 13.0}


def a_result(*, tilt_deg: float | None = 4.0) -> dict:
    """A study result of small made-up runs: 36 training configurations × 6 readings,
    18 test configurations × 6 readings, fractions 25 % and 100 %."""
    settings = asdict(StudySettings(train_plan="plans/small-36.toml", test_plan="plans/grid-18.toml",
                                    fractions=(0.25, 1.0), val_fraction=0.25, ablation_fraction=0.25))
    rows = [row(0.25, 7, 2), row(1.0, 27, 9)]
    physics = [{**row(0.25, 7, 2), "selected": ["sensor_gain"], "dipole": errors(1.5, 5.0),
                "physics": errors(0.3, 0.4), "physics_pirnet": row(0.25, 7, 2)}]
    return {"settings": settings, "seed": 17, "machine": {"cpus": 3, "torch": "x"},
            "timings_s": {"total": 66.0, "pretrain full plain": 9.0},
            "train_run": {"plan": "small-36", "n_configs": 36, "samples_per_config": 6},
            "test_run": {"plan": "grid-18", "n_configs": 18, "samples_per_config": 6},
            "magnetization_tilt_deg": tilt_deg, "dipole": row(0.0, 0, 0),
            "pirnet": {"pirnet-plain": [row(0.0, 0, 0), *rows]}, "resnet": rows,
            "resnet_seen_poses": {**errors(0.2, 0.3), "fraction": 1.0, "train_readings": [0, 5],
                                  "scored_readings": [5, 6], "n_scored": 27},
            "ablation": {"full": [rows[0]], "no-pdiv": [rows[0]]},
            "float64_check": {"fraction": 0.25, "float64": errors(0.7, 0.9)},
            "physics_base": {"rows": physics}}


def test_the_prose_takes_its_numbers_from_the_run():
    text = markdown(a_result(), "figures/f.png", "calib study few-shot --quick")
    assert text.startswith(MARK_BEGIN)
    assert "`small-36` (36 × 6)" in text
    assert "`grid-18` (18 × 6, positions not in the training plan" in text
    assert "over the 18 test configurations" in text
    assert "25 % of each for early stopping" in text
    assert "readings 0–4 of all 100 % of the configurations" in text and "readings 5–5 of 27" in text
    assert "The bench's 4° magnetisation tilt" in text
    for default in ("288", "120", "× 50", "5.5°"):  # the default plans' and bench's numbers
        assert default not in text


def test_no_tilt_sentence_for_a_bench_without_tilt():
    assert "magnetisation tilt" not in markdown(a_result(tilt_deg=None), "f.png", "calib study few-shot")


@pytest.mark.parametrize("before", ["# Results\n\nintro\n", "# Results\n\nintro\n\n" + MARK_BEGIN + "\nold\n"
                                    + MARK_END + "\n\n## Later\n\nkept\n"])
def test_write_section_rewrites_only_its_section(tmp_path, before):
    path = tmp_path / "results.md"
    path.write_text(before)
    write_section(path, markdown(a_result(), "f.png", "calib study few-shot"))
    after = path.read_text()
    assert after.startswith("# Results\n\nintro\n") and "\nold\n" not in after
    assert after.count(MARK_BEGIN) == 1 and after.count(MARK_END) == 1
    assert ("## Later\n\nkept\n" in after) == ("## Later" in before)
    assert [p.name for p in tmp_path.iterdir()] == ["results.md"]  # no temporary file left
