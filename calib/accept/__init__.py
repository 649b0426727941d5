"""`calib accept`: the acceptance run a reviewer signs — criteria (:mod:`.criteria`), the run
on validation configurations that training never saw (:mod:`.run`), and acceptance.json with
the self-contained report (:mod:`.report`)."""

from calib.accept.criteria import DEFAULT_CRITERIA, Criteria, Criterion, load_criteria
from calib.accept.report import OUTPUTS, write_report
from calib.accept.run import Acceptance, AcceptanceError, held_out_configs, run_acceptance

__all__ = ["DEFAULT_CRITERIA", "OUTPUTS", "Acceptance", "AcceptanceError", "Criteria", "Criterion",
           "held_out_configs", "load_criteria", "run_acceptance", "write_report"]
