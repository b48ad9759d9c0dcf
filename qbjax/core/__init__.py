"""The jitted core: everything one flight is made of, in JAX, with no host-side I/O.

`params` (the Qball-X4's parameters), `plant` (the rigid body, rotor lags and mixer),
`reference` (the square and other paths), `scenario` (what one flight flies: the true
plant, faults, sensors, disturbances), `integrators`, `rollout` (one jitted, vmapped scan
with the metrics accumulated in it) and `controllers` (the control laws and the FDD).
Nothing here imports pandas or matplotlib, nor anything of qbjax outside this package
except `qbjax.errors`; the host packages (study, sweep, tune, report, cli) import from here.
"""
