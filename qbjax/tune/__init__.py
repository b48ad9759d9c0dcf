"""Gain tuning by differentiating through the batched rollout, and gradient-free baselines.

- `qbjax.tune.space`: the gain space (bounds, the unconstrained map z -> gains);
- `qbjax.tune.objective`: the robust tracking cost, the `Problem`, validation;
- `qbjax.tune.gradient`: the optax loop with its skips, rollback, checkpoints and history
  (shared with `qbjax.calibrate`);
- `qbjax.tune.baseline`: CMA-ES (pycma) and random search on the same objective and budget;
- `qbjax.tune.config`: the tuning file and the problem it describes;
- `qbjax.tune.heldout`: the held-out test and the paired comparison of candidates;
- `qbjax.tune.workflow`: a whole job (`run_job`: resume, baseline, held-out test, install),
  what ``qbjax tune`` runs.
"""

from qbjax.tune.baseline import (
    Baseline,
    _cma,  # noqa: F401  (pycma's CMA-ES as the baseline builds it; tests start one)
    population_loss,
    run_baseline,
)
from qbjax.tune.config import (
    TuneConfig,
    build_problem,
    load_tune_config,
    parse_tune_config,
    sim_configs,
    start_gains,
    stream,
)
from qbjax.tune.gradient import (
    Schedule,
    TuneState,
    config_hash,
    init_state,
    load_checkpoint,
    run,
    save_checkpoint,
    train_step,
)
from qbjax.tune.heldout import compare, heldout_scenarios, heldout_table, rollouts_to_reach
from qbjax.tune.objective import (
    Objective,
    Problem,
    Sampler,
    aggregate,
    evaluate,
    make_loss,
    rollout_cost,
    validate,
)
from qbjax.tune.space import NOT_TUNED, GainSpace, gain_names, make_space
from qbjax.tune.workflow import (
    TuneResult,
    history_frame,
    install_if_safer,
    load_job,
    run_job,
    write_gains,
    write_history,
)

__all__ = [
    "NOT_TUNED", "Baseline", "GainSpace", "Objective", "Problem", "Sampler", "Schedule",
    "TuneConfig", "TuneResult", "TuneState", "aggregate", "build_problem", "compare",
    "config_hash", "evaluate", "gain_names", "heldout_scenarios", "heldout_table",
    "history_frame", "init_state", "install_if_safer", "load_checkpoint", "load_job",
    "load_tune_config", "make_loss", "make_space", "parse_tune_config", "population_loss",
    "rollout_cost", "rollouts_to_reach", "run", "run_baseline", "run_job", "save_checkpoint",
    "sim_configs", "start_gains", "stream", "train_step", "validate", "write_gains",
    "write_history",
]
