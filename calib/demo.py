"""`calib demo`: the whole calibration workflow on the simulated bench, in one command.

Every step is the command a user would type at the bench, printed before it runs and run in
this process by the same CLI (the same checks, progress bars and messages), so the demo
teaches the workflow as it shows it:

1. ``calib collect`` a training run (``paper-288``: 288 configurations × 50 readings) and
2. a validation run (``test-120``: 120 configurations on positions the training run never
   visits) through the real serial protocol, robot and tracker code of the simulated bench;
3. ``calib select`` a few-shot subset (20 %, an even spread of positions and axes);
4. ``calib diagnose`` those few configurations: which unmodelled effects the bench has;
5. ``calib pretrain`` PIRNet on the simulated corpus, unless the project's own pretrained
   prior for this bench is used (``--prior``, the default when it ships);
6. ``calib finetune`` it on the subset, correcting the diagnosed physics;
7. ``calib lut`` a coarse lookup table from the fine-tuned model;
8. ``calib accept`` every method on the validation run: the report a reviewer signs.

Everything goes under one folder (``--out``, default ``demo/``), laid out as the workflow's
folders (``datasets/``, ``models/``, ``luts/``, ``reports/``); ``--resume`` continues an
interrupted demo where it stopped: a step whose outputs are whole is skipped, a run or table
stopped half-way is resumed by its own ``--resume`` (never skipped: nothing builds on half
the data), a step with only some of its outputs is done again, and so is every step after
one that ran (their inputs changed); ``--overwrite`` passes ``--overwrite`` to every step.
The demo's folder is locked while it runs (:func:`calib.data.files.own_output`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from calib.config.loader import PROCEDURES_DIR
from calib.errors import UserError

#: The prior ``calib pretrain --out …`` produced for the default simulated bench (plain
#: corpus, seed 0), shipped so the demo need not spend minutes pretraining; its
#: ``.log.json`` beside it says how it was made.
SHIPPED_PRIOR = Path(__file__).resolve().parent / "sim" / "priors" / "sim-plain.pt"


@dataclass
class Step:
    """One command of the workflow: what it does, the argv after ``calib``, and the files
    it leaves (all present: the step is done, and ``--resume`` skips it)."""

    title: str
    argv: list[str]
    outputs: list[Path] = field(default_factory=list)
    #: its output is written resumably (collect's run, the LUT's <out>.partial): a stopped one is continued
    resumable: bool = False
    #: it reads what earlier steps made: done again when one of them ran
    depends: bool = True

    def command_line(self) -> str:
        import shlex

        return "calib " + " ".join(shlex.quote(a) for a in self.argv)

    def done(self) -> bool:
        return self.state() == "done"

    def state(self) -> str:
        """``done`` (every output there and whole), ``partial`` (a resumable output stopped
        half-way: a run short of its plan, a table's ``.partial``), ``some`` (only some
        outputs there) or ``absent``."""
        from calib.data.completeness import run_completeness
        from calib.lut.table_file import partial_path

        there = [p for p in self.outputs if p.exists()]
        if self.resumable:
            out = self.outputs[0]
            if not out.exists() and partial_path(out).exists():
                return "partial"
            c = run_completeness(out) if out.exists() else None
            if c is not None and not c.complete:
                return "partial"
        if there and len(there) == len(self.outputs):
            return "done"
        return "some" if there else "absent"

    def to_run(self, *, resume: bool, overwrite: bool, redo: bool) -> list[str] | None:
        """The argv to run this step with (None: skip it, it is done): under ``resume``, a
        stopped output resumed, a half-made or stale one (``redo``: an earlier step ran, so
        what it was made from changed) made again — a stopped table too: resumed, it would
        be built on the model the earlier run made, not on this run's."""
        if overwrite:
            return [*self.argv, "--overwrite"]
        if not resume:
            return list(self.argv)
        state = self.state()
        stale = redo and self.depends
        if state == "done" and not stale:
            return None
        if state == "partial" and not stale:
            return [*self.argv, "--resume"]
        return [*self.argv, "--overwrite"] if state in ("done", "some", "partial") else list(self.argv)


def plan_steps(out: Path, *, bench: Path | None = None, prior: Path | None = SHIPPED_PRIOR,
               fraction: float = 0.2, finetune_s: float = 90.0, seed: int = 0, pdf: bool = False) -> list[Step]:
    """The demo's commands, in order, writing under ``out``. ``prior=None`` pretrains one."""
    bench = Path(bench) if bench is not None else PROCEDURES_DIR / "bench" / "sim.toml"
    plans = PROCEDURES_DIR / "plans"
    data, models, luts = out / "datasets", out / "models", out / "luts"
    train, val = data / "train.h5", data / "validation.h5"
    subset, diag = out / "subset.json", out / "diagnosis"
    model, lut = models / "magnet.pt", luts / "magnet.h5"
    report = out / "reports" / "magnet"
    b = ["--bench", str(bench)]
    steps = [
        Step("collect a training run: 288 configurations × 50 readings", ["collect", *b, "--plan",
             str(plans / "paper-288.toml"), "--out", str(train)], [train], resumable=True, depends=False),
        Step("collect a validation run: 120 configurations the training never visits",
             ["collect", *b, "--plan", str(plans / "test-120.toml"), "--out", str(val)], [val], resumable=True,
             depends=False),
        Step(f"select a few-shot subset: {fraction:.0%} of the training configurations",
             ["select", str(train), "--fraction", f"{fraction:g}", "--seed", str(seed), "--out", str(subset)], [subset]),
        Step("diagnose those configurations: the bench's unmodelled effects",
             ["diagnose", str(train), "--subset", str(subset), "--out", str(diag)],
             [diag / "diagnosis.json", diag / "physics.json", diag / "report.html"]),
    ]
    if prior is None:
        prior = models / "pretrained.pt"
        steps.append(Step("pretrain PIRNet on the simulated corpus", ["pretrain", *b, "--seed", str(seed),
                                                                        "--out", str(prior)], [prior]))
    steps += [
        Step("fine-tune PIRNet on the subset, correcting the diagnosed physics",
             ["finetune", str(train), "--pretrained", str(prior), "--subset", str(subset), "--physics",
              str(diag / "physics.json"), "--max-time", f"{finetune_s:g}", "--seed", str(seed), "--out", str(model)],
             [model]),
        Step("build a coarse lookup table from the fine-tuned model",
             ["lut", "--model", str(model), "--grid", str(PROCEDURES_DIR / "lut" / "coarse.toml"), "--out", str(lut)], [lut],
             resumable=True),
        Step("accept: every method on the validation run, and the report a reviewer signs",
             ["accept", str(val), "--model", str(model), "--lut", str(lut), "--physics", str(diag / "physics.json"),
              "--diagnosis", str(diag / "diagnosis.json"), "--out", str(report), *(["--pdf"] if pdf else [])],
             [report / "acceptance.json", report / "report.html"]),
    ]
    return steps


def check_demo_folder(out: Path) -> None:
    """``--out`` must be a folder or a name one can be made at; it is then locked for this
    demo (a second demo on it is refused, naming the first)."""
    from calib.data.files import check_folder_output, own_output

    check_folder_output(out, f"--out {out}", give="a folder for the demo")
    own_output(out, f"--out {out}")


def existing_outputs(steps: list[Step]) -> list[Path]:
    """The outputs of ``steps`` that exist already (a demo run before this one)."""
    return [p for s in steps for p in s.outputs if p.exists()]


def demo_steps(out: Path, *, pretrain: bool = False, resume: bool = False, overwrite: bool = False,
               fraction: float = 0.2, finetune_s: float = 90.0, seed: int = 0, pdf: bool = False
               ) -> tuple[list[Step], Path | None]:
    """``calib demo``'s steps in ``out`` (:func:`plan_steps`) and the shipped prior they use
    (None: ``pretrain``, or no prior shipped), once its options are checked: where a demo is
    already, ``resume`` continues it or ``overwrite`` redoes it."""
    if resume and overwrite:
        raise UserError("--resume keeps a previous demo's outputs and --overwrite replaces them: give one of them")
    check_demo_folder(out)
    prior = None if pretrain or not SHIPPED_PRIOR.is_file() else SHIPPED_PRIOR
    steps = plan_steps(out, prior=prior, fraction=fraction, finetune_s=finetune_s, seed=seed, pdf=pdf)
    found = existing_outputs(steps)
    if found and not (resume or overwrite):
        raise UserError(f"--out {out}: a demo is there already ({len(found)} outputs, e.g. {found[0]}); pass "
                        "--resume to continue it or --overwrite to redo it")
    return steps, prior
