"""Figures (host side, matplotlib Agg): `flight` draws one flight's trajectories (the
thesis' Figs. 4-1..4-10), `sweep` the figures of a Monte Carlo sweep or a tuning run."""

from qbjax.report.figures.flight import REF_STYLE, STYLE, flight_figures  # noqa: F401
