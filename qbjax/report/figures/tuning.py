"""The figure of a tuning run: training and validated loss against the training rollouts flown."""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from qbjax.report.figures.style import OKABE_ITO, REPORT_STYLE, WIDTH, NothingToDraw  # noqa: E402


def tuning_history_figure(histories: Mapping[str, pd.DataFrame]):
    """Training and validated loss of each tuning method against training rollouts.

    Args:
        histories: method -> history dataframe (columns rollouts, loss, val_loss, and
            best_val when present).
    """
    hs = {m: h for m, h in histories.items() if len(h) and "rollouts" in h and "loss" in h}
    if not hs:
        raise NothingToDraw("no history rows")
    with plt.rc_context(REPORT_STYLE):
        fig, ax = plt.subplots(figsize=(WIDTH * 0.8, 3.0))
        for j, (m, h) in enumerate(hs.items()):
            c = OKABE_ITO[j % len(OKABE_ITO)]
            loss = h["loss"].to_numpy(float)
            ok = np.isfinite(loss)
            ax.plot(h["rollouts"][ok], loss[ok], color=c, alpha=0.45, linewidth=0.9,
                    marker="." if ok.sum() < 30 else None, label=f"{m}: training batch")
            v = h.dropna(subset=["val_loss"]) if "val_loss" in h else h.iloc[:0]
            if len(v):
                ax.plot(v["rollouts"], v["val_loss"], "o-", color=c, markersize=3.5,
                        linewidth=1.3, label=f"{m}: validation")
        vals = np.concatenate([h[c].to_numpy(float) for h in hs.values()
                               for c in ("loss", "val_loss") if c in h])
        vals = vals[np.isfinite(vals)]
        if vals.size and vals.min() > 0 and vals.max() / vals.min() > 10:
            ax.set_yscale("log")
        ax.set_xlabel("training rollouts flown")
        ax.set_ylabel("loss (robust tracking cost)")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5))
        ax.set_title("Gain tuning history", loc="left")
        fig.tight_layout()
    return fig
