"""qbjax: JAX-vectorised Monte Carlo robustness studies of Qball-X4 quadrotor controllers."""

__version__ = "0.1.0"
