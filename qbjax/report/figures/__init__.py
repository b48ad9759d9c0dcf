"""Figures (host side, matplotlib Agg), by what they show:

- `flight`: one flight's trajectories, the thesis' figure set (Figs. 4-1..4-10):
  `flight_figures`, used by `qbjax simulate` and the chapter studies;
- `sweep`: a Monte Carlo sweep (error envelopes, RMSE distributions, success against fault
  magnitude and onset, sensitivity, detection delays);
- `tuning`: a tuning run's loss history;
- `style`: the styles, palette and writers they share.
"""

from qbjax.report.figures.flight import flight_figures
from qbjax.report.figures.style import REF_STYLE, STYLE

__all__ = ["REF_STYLE", "STYLE", "flight_figures"]
