"""Reports for papers: the figures and tables of a sweep or tuning results folder.

    qbjax report results/fault15                  # -> results/fault15/report/
    report = qbjax.report.build_report("results/fault15", formats=("png",))

A report folder holds::

    report.html           one self-contained page: figures (embedded PNG), tables, the
                          resolved config and the manifest, to share a study as one file
    report.md             the same page in Markdown, linking the files below
    report.json           what was written, and why any figure or table was left out
    figures/<name>.png, .pdf
    tables/<name>.md, .tex (booktabs), .csv (full precision)

Figures of a sweep (each drawn only when the study holds what it needs; otherwise the
report says why in its place):

    error_envelope         |position error| over time per controller: median and 5-95 %
                           band of the recorded rollouts (traces.parquet), fault onset
                           marked; a crashed rollout leaves the envelope at its crash
    error_envelope_onset   the same against time since the fault onset (onsets that vary)
    rmse_distribution      RMSE per controller over the crash-free rollouts (box and dots)
    success_overall        success rate (Wilson) and mean RMSE conditional on no crash
                           (BCa bootstrap), the crash rate beside it, per controller
    success_vs_magnitude   success rate per fault-magnitude bin, Wilson intervals, n per bin
    success_heatmap        success rate over fault magnitude x onset, per controller; every
                           cell prints its n, cells under ``min_n`` rollouts are grey
    sensitivity            Spearman rank correlation of RMSE with every factor that varies
                           (a crash ranks as the worst RMSE; phases as sine and cosine;
                           Holm-corrected over the table) beside the first-order Sobol
                           index of the RMSE's rank
    fdd_delay              detection delays of the FDD (the AFTC's ``ctrl_fdd_*`` columns)

Tables: ``windows_x/y/z`` (the thesis' layout of Tables 4-1..4-3 and 5-1..5-3: per-window
mean and variance of one axis, the reference and each controller), ``robustness`` (per
controller: success and crash rates, RMSE conditional on no crash and the unconditional
RMSE risk with a crash as the worst outcome, recovery counts and Kaplan-Meier median,
differences to the baseline) and one per summary group (``robustness_<group>``, with n in
every row), ``paired`` (differences of every two controllers on the same scenarios:
Newcombe / McNemar for success, BCa for metrics), ``time_to_event`` (recovery, crash and
detection as censored times), ``sensitivity``, ``sobol``, ``success_by_fault_k``,
``success_grid``, ``fdd`` and ``envelope`` (the quantiles drawn). The statistical
conventions are those of `qbjax.stats`.

A tuning folder (what `qbjax tune` writes: ``history.parquet``, and with ``--baseline`` and
``--test`` also ``baseline_history.parquet``, ``heldout.parquet`` and
``heldout_summary.csv``) gives the history figure (``tuning_history``), the before/after
table on the held-out test set (``before_after``) and the gains side by side (``gains``).

Where each part lives: `load` (a sweep's folder through the sweep's one folder model,
`qbjax.sweep.folder.SweepResult`, and a tuning folder), `analysis` (what the report
computes from the rollouts: envelopes, binned success, sensitivity, FDD, the held-out
comparison; the statistical methods are `qbjax.stats`), `tables` (every table's
content and its Markdown/LaTeX form), `figures` (`figures.flight`: one flight;
`figures.sweep`: a sweep; `figures.tuning`; `figures.style`), `sections` (what a sweep or
tuning page shows, one function per section), `page` (the writer of report.md, .html and
.json), `names` (display names) and `driver` (`build_report`, which `qbjax report` calls).
A new figure: a function in `figures.sweep` drawing a table from `analysis`, and one
``w.figure(...)`` call in the section of `sections` where it belongs.

Writing is atomic (`qbjax.atomic.folder`): the report is built in a temporary folder beside
the target and moved into place, so a failed report leaves nothing behind and an old
report stays whole until the new one replaces it. A results folder that lacks a file the
report needs is a `ConfigError` naming the file, raised before anything is written.
"""

# The package's API: the names below are what callers import from `qbjax.report`.
from qbjax.report.analysis import (  # noqa: F401
    CIRCULAR_SUFFIX,
    FDD_ROTOR,
    FDD_TIME,
    SENSITIVITY_EXCLUDE,
    binned_success,
    envelope_table,
    error_traces,
    fault_rows,
    fdd_tables,
    gains_table,
    mask_after_crash,
    sensitivity_table,
    sensitivity_terms,
    spearman,
    spearman_p,
    success_grid,
    varied_factors,
)
from qbjax.report.driver import (  # noqa: F401
    FIGURE_FORMATS,
    MIN_CELL_N,
    Report,
    build_report,
    default_out,
)
from qbjax.report.load import (  # noqa: F401
    TUNING_HISTORY,
    TuningData,
    gains_flown,
    load_sweep,
    load_tuning,
    result_kind,
)
from qbjax.report.names import FACTOR_NAMES, NAMES, display_names  # noqa: F401
from qbjax.report.page import FIGURE_TITLES  # noqa: F401
from qbjax.report.tables import fdd_display, time_to_event_table  # noqa: F401
