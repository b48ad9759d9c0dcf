"""Figures of one flight in the thesis' set (Figs. 4-1..4-10 and their SMC/BSC twins).

Host side: uses matplotlib (Agg). Every function takes the recorded trajectory of
`qbjax.core.rollout` (``out["record"]``, NumPy arrays) and returns the written paths.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from qbjax.report.figures.style import REF_STYLE, STYLE  # noqa: E402


def _save(fig, path: Path, formats=("png",)) -> list[Path]:
    out = []
    for ext in formats:
        p = path.with_suffix("." + ext)
        fig.savefig(p, bbox_inches="tight")
        out.append(p)
    plt.close(fig)
    return out


def _mark(ax, t_mark: float | None):
    if t_mark is not None and np.isfinite(t_mark):
        ax.axvline(t_mark, color="tab:red", linestyle=":", linewidth=1.0, label="fault onset")


def flight_figures(
    records: Mapping[str, Mapping[str, np.ndarray]],
    out_dir: str | Path,
    fault_onset: float | None = None,
    formats=("png",),
) -> list[Path]:
    """The thesis' figure set for one or more flights of the same reference.

    Args:
        records: label (e.g. controller name) -> recorded trajectory with keys t, state,
            ref, U, F_cmd, F.
        out_dir: folder to write into (created).
        fault_onset: time to mark on the time axes [s], if any.
        formats: file formats ("png", "pdf").

    Returns:
        The written files: path3d, tracking, attitude, inputs, forces.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    first = next(iter(records.values()))
    t, ref = first["t"], first["ref"]
    many = len(records) > 1
    with plt.rc_context(STYLE):
        # 3-D path.
        fig = plt.figure(figsize=(5.5, 4.5))
        ax = fig.add_subplot(projection="3d")
        ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], **REF_STYLE)
        for name, r in records.items():
            s = r["state"]
            ax.plot(s[:, 0], s[:, 2], s[:, 4], label=name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title("3-D path")
        ax.legend(loc="upper left")
        written += _save(fig, out_dir / "path3d", formats)

        # Position tracking.
        fig, axs = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
        for j, (ax, lab) in enumerate(zip(axs, ("x", "y", "z"), strict=True)):
            ax.plot(t, ref[:, j], **REF_STYLE)
            for name, r in records.items():
                ax.plot(r["t"], r["state"][:, 2 * j], label=name if many else "actual")
            _mark(ax, fault_onset)
            ax.set_ylabel(f"{lab} [m]")
        axs[0].legend(loc="upper right", ncol=4)
        axs[-1].set_xlabel("time [s]")
        fig.suptitle("Position tracking")
        written += _save(fig, out_dir / "tracking", formats)

        # Attitude.
        fig, axs = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
        for j, (ax, lab) in enumerate(zip(axs, ("pitch θ", "roll φ", "yaw ψ"), strict=True)):
            for name, r in records.items():
                ax.plot(r["t"], np.degrees(r["state"][:, 6 + 2 * j]), label=name)
            _mark(ax, fault_onset)
            ax.set_ylabel(f"{lab} [deg]")
        if many:
            axs[0].legend(loc="upper right", ncol=4)
        axs[-1].set_xlabel("time [s]")
        fig.suptitle("Attitude")
        written += _save(fig, out_dir / "attitude", formats)

        # Control inputs u1..u4 (U = Gamma F of the commands).
        units = ("u1 [m/s²]", "u2 [1/(m s²)]", "u3 [1/(m s²)]", "u4 [1/(m s²)]")
        fig, axs = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
        for j, ax in enumerate(axs):
            for name, r in records.items():
                ax.plot(r["t"], r["U"][:, j], label=name)
            _mark(ax, fault_onset)
            ax.set_ylabel(units[j])
        if many:
            axs[0].legend(loc="upper right", ncol=4)
        axs[-1].set_xlabel("time [s]")
        fig.suptitle("Control inputs (U = Γ F)")
        written += _save(fig, out_dir / "inputs", formats)

        # Rotor forces: delivered (solid) and commanded (thin).
        fig, axs = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
        for j, ax in enumerate(axs):
            for k, (name, r) in enumerate(records.items()):
                color = f"C{k}"
                ax.plot(r["t"], r["F"][:, j], color=color, label=f"{name} delivered"
                        if many else "delivered")
                ax.plot(r["t"], r["F_cmd"][:, j], color=color, linewidth=0.6, alpha=0.6,
                        label=f"{name} commanded" if many else "commanded")
            _mark(ax, fault_onset)
            ax.set_ylabel(f"F{j + 1} [N]")
        axs[0].legend(loc="upper right", ncol=4)
        axs[-1].set_xlabel("time [s]")
        fig.suptitle("Rotor forces")
        written += _save(fig, out_dir / "forces", formats)
    return written
