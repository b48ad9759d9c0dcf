"""Fixed-step integrators. They know nothing of quadrotors: ``f(state, *args) -> dstate``."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp

VectorField = Callable[..., jnp.ndarray]


def euler(f: VectorField, state: jnp.ndarray, dt: float, *args) -> jnp.ndarray:
    """One explicit Euler step (first order)."""
    return state + dt * f(state, *args)


def rk4(f: VectorField, state: jnp.ndarray, dt: float, *args) -> jnp.ndarray:
    """One classical Runge-Kutta step (fourth order); `args` are held over the step."""
    k1 = f(state, *args)
    k2 = f(state + 0.5 * dt * k1, *args)
    k3 = f(state + 0.5 * dt * k2, *args)
    k4 = f(state + dt * k3, *args)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


INTEGRATORS: dict[str, Callable[..., jnp.ndarray]] = {"euler": euler, "rk4": rk4}
