"""Calibration of the disturbance and sensor model to the thesis' flight tests, by gradient.

- `qbjax.calibrate.flight_tests`: Tables 4-1..4-3 and 5-1..5-3 as data
  (``qbjax/data/flight_tests.csv``) and which windows count;
- `qbjax.calibrate.world`: the fitted parameters, their bounds and the scenario leaves
  they set;
- `qbjax.calibrate.loss`: the flights' targets and the loss that matches them;
- `qbjax.calibrate.fit`: the fit (the gain tuner's loop and checkpoints,
  `qbjax.tune.gradient`, with iterate averaging);
- `qbjax.calibrate.config`: the calibration file, the preset and the studies it generates;
- `qbjax.calibrate.report`: today's and the calibrated worlds beside the flights;
- `qbjax.calibrate.workflow`: a whole job (`run_job`), what ``qbjax calibrate`` runs.
"""

from qbjax.calibrate.config import (
    CalibConfig,
    StudyGen,
    build_problem,
    calibrated_study,
    generate_study,
    load_calib_config,
    parse_calib_config,
    preset_sections,
    unit_study,
    write_preset,
)
from qbjax.calibrate.fit import (
    Problem,
    Schedule,
    State,
    fly_stats,
    init_state,
    load_checkpoint,
    result,
    run,
    save_checkpoint,
    train_step,
)
from qbjax.calibrate.flight_tests import FlightTests, load_flight_tests
from qbjax.calibrate.loss import (
    OFFSET_EPS,
    Targets,
    Weights,
    flight_targets,
    make_loss,
    measured_stats,
    target_args,
)
from qbjax.calibrate.workflow import CalibResult, run_job
from qbjax.calibrate.world import KINDS, LEAVES, CalibParam, Space, register_leaf

__all__ = [
    "KINDS", "LEAVES", "OFFSET_EPS", "CalibConfig", "CalibParam", "CalibResult",
    "FlightTests", "Problem", "Schedule", "Space", "State", "StudyGen", "Targets", "Weights",
    "build_problem", "calibrated_study", "flight_targets", "fly_stats", "generate_study",
    "init_state", "load_calib_config", "load_checkpoint", "load_flight_tests", "make_loss",
    "measured_stats", "parse_calib_config", "preset_sections", "register_leaf", "result",
    "run", "run_job", "save_checkpoint", "target_args", "train_step", "unit_study",
    "write_preset",
]
