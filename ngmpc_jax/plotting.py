"""Plots (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_step_responses"]


def plot_step_responses(path, Ts: float, results: list[dict], title: str) -> None:
    """Position and valve command against time for each distance, as the paper's Figure 8."""
    fig, (ax_y, ax_u) = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1.4]})
    for row in results:
        y = np.asarray(row["y_mm"])
        t = np.arange(y.size) * Ts
        line, = ax_y.plot(t, y, label=f"{row['distance_mm']:g} mm")
        ax_y.axhline(row["distance_mm"], color=line.get_color(), lw=0.6, ls="--")
        ax_u.plot(t, row["u_pwm"], color=line.get_color(), lw=0.8)
    t_end = max(np.asarray(r["y_mm"]).size for r in results) * Ts
    settle = [r["settling_time_s"] for r in results if r["settling_time_s"] is not None]
    ax_y.set_xlim(0, min(t_end, max(3.0, 2.5 * max(settle, default=1.0))))
    ax_y.set_ylabel("position y [mm]")
    ax_y.set_title(title)
    ax_y.legend(loc="lower right")
    ax_y.grid(alpha=0.3)
    ax_u.set_ylabel("u [PWM counts]")
    ax_u.set_xlabel("time [s]")
    ax_u.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
