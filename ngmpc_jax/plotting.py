"""Plots (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .nonlinear_gain import k_nl  # noqa: E402
from .config import ExperimentConfig, default_of  # noqa: E402

__all__ = ["plot_step_responses"]


def _save(fig, path) -> None:
    """Lay out, write at 120 dpi and close: how every figure of the package ends."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _step_figure():
    """A position panel over a valve-command panel, sharing the time axis (the paper's Figure 8 layout)."""
    return plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1.4]})


def _finish_step_figure(fig, ax_y, ax_u, path, title: str) -> None:
    ax_y.set_ylabel("position y [mm]")
    ax_y.set_title(title)
    ax_y.legend(loc="lower right")
    ax_y.grid(alpha=0.3)
    ax_u.set_ylabel("u [PWM counts]")
    ax_u.set_xlabel("time [s]")
    ax_u.grid(alpha=0.3)
    _save(fig, path)


def plot_step_responses(path, Ts: float, results: list[dict], title: str) -> None:
    """Position and valve command against time for each distance, as the paper's Figure 8, over a
    zoom on the error r - y: a limit cycle of 1 mm, invisible at the scale of a 150 mm step, shows
    there (the zoom's scale is set by the error over the second half of the run)."""
    fig, (ax_y, ax_e, ax_u) = plt.subplots(3, 1, figsize=(8, 7.6), sharex=True,
                                           gridspec_kw={"height_ratios": [3, 1.6, 1.4]})
    late = []
    for row in results:
        y = np.asarray(row["y_mm"], np.float64)
        t = np.arange(y.size) * Ts
        e = row["distance_mm"] - y
        line, = ax_y.plot(t, y, label=f"{row['distance_mm']:g} mm")
        ax_y.axhline(row["distance_mm"], color=line.get_color(), lw=0.6, ls="--")
        ax_e.plot(t, e, color=line.get_color(), lw=0.9)
        ax_u.plot(t, row["u_pwm"], color=line.get_color(), lw=0.8)
        tail = e[y.size // 2:]
        late.append(float(np.max(np.abs(tail[np.isfinite(tail)]), initial=0.0)))
    t_end = max(np.asarray(r["y_mm"]).size for r in results) * Ts
    settle = [r["settling_time_s"] for r in results if r["settling_time_s"] is not None]
    ax_y.set_xlim(0, min(t_end, max(3.0, 2.5 * max(settle, default=1.0))))
    zoom = max(0.05, 1.5 * max(late, default=0.0))
    ax_e.set_ylim(-zoom, zoom)
    ax_e.axhline(0.0, color="k", lw=0.6)
    ax_e.set_ylabel("error r - y [mm]\n(zoom)")
    ax_e.grid(alpha=0.3)
    _finish_step_figure(fig, ax_y, ax_u, path, title)


def plot_histograms(path, metrics: dict, names, title: str, distances=None) -> None:
    """One panel per metric, one histogram per distance (``metrics[name]`` is ``(n, n_distances)``),
    over the scenarios with finite values. A metric with one value everywhere (max |u| = 255 when
    every move saturates) is said in words, not drawn as a bar inside round-off."""
    names = list(names)
    cols = 3
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.1 * rows), squeeze=False)
    first = np.asarray(metrics[names[0]])
    n_dist = first.shape[1] if first.ndim == 2 else 1
    labels = [f"{d:g} mm" for d in distances] if distances is not None else [f"distance {j}" for j in range(n_dist)]
    for ax, name in zip(axes.ravel(), names):
        X = np.asarray(metrics[name], np.float64).reshape(-1, n_dist)
        fin = X[np.isfinite(X)]
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
        if fin.size and np.ptp(fin) <= 1e-9 * max(1.0, float(np.max(np.abs(fin)))):
            ax.text(0.5, 0.5, f"{float(fin[0]):g} in all {fin.size}\n(scenario, distance) pairs"
                    + ("" if fin.size == X.size else f"\n({X.size - fin.size} not finite)"), ha="center", va="center",
                    transform=ax.transAxes, fontsize=11)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        bins = np.histogram_bin_edges(fin, bins=40) if fin.size else 10
        for j in range(n_dist):
            x = X[:, j][np.isfinite(X[:, j])]
            ax.hist(x, bins=bins, histtype="step", lw=1.3, color=f"C{j}", label=labels[j])
        ax.ticklabel_format(axis="x", useOffset=False)
        ax.set_ylabel("scenarios")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_envelope(path, envelope: dict, title: str,
                  band: float = default_of(ExperimentConfig, "settling_band")) -> None:
    """Median and p5-p95 band of the step responses, one colour per distance (the time axis ends
    after the p95 response has entered the settling ``band``)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    t_end = 0.0
    for r, (t, p5, p50, p95) in sorted(envelope.items()):
        line, = ax.plot(t, p50, label=f"{r:g} mm (median)")
        ax.fill_between(t, p5, p95, color=line.get_color(), alpha=0.25, lw=0)
        ax.axhline(r, color=line.get_color(), lw=0.6, ls="--")
        inside = np.nonzero(np.abs(p95 - r) > band * r)[0]
        t_end = max(t_end, t[inside[-1]] if inside.size else 0.0)
    ax.set_xlim(0, max(2.0, min(t[-1], 2.0 * t_end + 0.5)))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position y [mm]")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_failures(path, failures: dict, n: int, title: str, failed: int | None = None) -> None:
    """Scenarios failing for each reason; ``failed`` (the scenarios failing for any reason) is the
    first bar. A scenario can fail for several reasons, so the reasons can add up to more."""
    fig, ax = plt.subplots(figsize=(7, 3.4))
    names = list(failures)
    counts = [failures[k] for k in names]
    if failed is None:
        failed = max(counts, default=0)
    if failed == 0 and not any(counts):
        ax.text(0.5, 0.5, f"no failures in {n} scenarios", ha="center", va="center", transform=ax.transAxes,
                fontsize=13)
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        ax.bar(["any reason"] + names, [failed] + counts, color=["tab:gray"] + ["tab:red"] * len(names))
        ax.set_ylabel(f"scenarios (of {n})")
        ax.tick_params(axis="x", labelsize=8, rotation=15)
        ax.grid(alpha=0.3, axis="y")
        ax.set_ylim(0, 1.4 * max([failed] + counts))   # room for the note above the bars
        ax.text(0.99, 0.95, "a scenario can fail for several reasons:\nthe reasons can add up to more than 'any reason'",
                ha="right", va="top", transform=ax.transAxes, fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_loss(path, losses: np.ndarray, best_restart: int, title: str) -> None:
    """Objective against step, one line per restart (``losses (steps, restarts)``). The axis is set
    by the best restart and the restarts' starting values; a restart that climbs far above them
    (a stability penalty running away) leaves the plot, with a note saying where and how high."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    losses = np.asarray(losses, np.float64)
    steps = np.arange(losses.shape[0])
    finite = losses[np.isfinite(losses)]
    log = bool(finite.size and finite.min() > 0 and finite.max() / finite.min() > 20)
    keep = np.concatenate([losses[:, best_restart], losses[0]])
    keep = keep[np.isfinite(keep)]
    top = None
    if keep.size:   # a value 100 times the best restart's and the starts' is a runaway; the rest fits
        runaway = float(np.max(keep)) * (100.0 if log else 3.0)
        tame = finite[finite <= runaway]
        top = float(np.max(tame)) * (1.5 if log else 1.05)
    notes = []
    for i in range(losses.shape[1]):
        ax.plot(steps, losses[:, i], lw=2.0 if i == best_restart else 0.9,
                label=f"restart {i}" + (" (best)" if i == best_restart else ""))
        col = losses[:, i]
        out = np.nonzero(np.isfinite(col) & (col > top))[0] if top is not None else []
        if len(out):
            notes.append(f"restart {i} leaves the plot at step {out[0]} (up to {np.nanmax(col):.3g})")
    ax.set_xlabel("step")
    ax.set_ylabel("objective" + (" (log scale)" if log else ""))
    if log:
        ax.set_yscale("log")
    if top is not None and finite.size:
        bottom = float(finite.min())
        ax.set_ylim(bottom / 2 if log else bottom - 0.05 * (top - bottom), top)
    if notes:
        ax.text(0.99, 0.97, "\n".join(notes), ha="right", va="top", transform=ax.transAxes, fontsize=8)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_before_after(path, Ts: float, before: list[dict], after: list[dict], env_before: dict, env_after: dict,
                      title: str) -> None:
    """Nominal step responses before (dashed) and after (solid) tuning, and the p5-p95 envelopes
    of the held-out perturbed plants before and after, at every distance."""
    fig, (ax_n, ax_e) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    t_end = 0.5
    for rb, ra in zip(before, after):
        yb, ya = np.asarray(rb["y_mm"]), np.asarray(ra["y_mm"])
        t = np.arange(ya.size) * Ts
        line, = ax_n.plot(t, ya, label=f"{ra['distance_mm']:g} mm tuned")
        ax_n.plot(t, yb, color=line.get_color(), ls="--", lw=0.9, label=f"{rb['distance_mm']:g} mm start")
        ax_n.axhline(ra.get("reference_mm", ra["distance_mm"]), color=line.get_color(), lw=0.5, ls=":")
        for r in (rb, ra):
            if r["settling_time_s"] is not None:
                t_end = max(t_end, r["settling_time_s"])
    for env, ls, alpha, tag in ((env_before, "--", 0.15, "start"), (env_after, "-", 0.3, "tuned")):
        for i, (r, (t, p5, p50, p95)) in enumerate(sorted(env.items())):
            color = f"C{i}"
            ax_e.plot(t, p50, color=color, ls=ls, lw=1.0, label=f"{r:g} mm {tag} (median)")
            ax_e.fill_between(t, p5, p95, color=color, alpha=alpha, lw=0)
    for ax in (ax_n, ax_e):
        ax.set_xlim(0, 2.0 * t_end + 0.3)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="lower right")
    ax_n.set_ylabel("position y [mm]")
    ax_n.set_title("nominal plant")
    ax_e.set_title("held-out perturbed plants: median and p5-p95" if env_before or env_after
                   else "held-out envelope: not drawn for a reference profile")
    fig.suptitle(title)
    _save(fig, path)


def plot_pareto(path, points: dict, front: np.ndarray, labels: tuple[str, str, str], title: str, *,
                best: int | None = None, axis_labels=None) -> None:
    """Points in the plane of the first two criteria, coloured by the third, the front ringed and
    ``best`` (the point of least objective) starred: all points (left) and a zoom on the front (right).
    ``axis_labels``: words for the three criteria (default: their column names)."""
    x, y, c = (np.asarray(points[k], np.float64) for k in labels)
    words = list(axis_labels or labels)
    ok = np.isfinite(x) & np.isfinite(y)
    f = front & ok
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, zoom in zip(axes, (False, True)):
        sc = ax.scatter(x[ok], y[ok], c=c[ok], s=14, cmap="viridis", vmin=0.0, vmax=max(1e-9, float(np.nanmax(c[ok], initial=0.0))))
        ax.scatter(x[f], y[f], s=60, facecolors="none", edgecolors="tab:red", label="Pareto front")
        if best is not None and ok[best]:
            ax.scatter([x[best]], [y[best]], marker="*", s=160, color="tab:orange", edgecolors="k", linewidths=0.6,
                       zorder=5, label="least objective" + ("" if front[best] else " (not on the front)"))
        if zoom and f.any():
            xs, ys = x[f], y[f]
            if best is not None and ok[best]:
                xs, ys = np.append(xs, x[best]), np.append(ys, y[best])
            dx = max(xs.max() - xs.min(), 0.05 * max(abs(xs.max()), 1e-3))
            dy = max(ys.max() - ys.min(), 0.05 * max(abs(ys.max()), 1e-3))
            ax.set_xlim(xs.min() - dx, xs.max() + 2 * dx)
            ax.set_ylim(ys.min() - dy, ys.max() + 2 * dy)
            ax.set_title("zoom on the front")
        else:
            ax.set_title(title)
        ax.set_xlabel(words[0])
        ax.set_ylabel(words[1])
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.colorbar(sc, ax=axes, label=words[2])
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_knl(path, k: float, e_max: float, title: str) -> None:
    """``k_nl(e) = cosh(k sat(e, e_max))`` against the error, as the paper's Figure 6."""
    e = np.linspace(-3 * e_max, 3 * e_max, 601)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(e, k_nl(e, k, e_max, np))
    ax.axvline(-e_max, color="k", lw=0.6, ls="--")
    ax.axvline(e_max, color="k", lw=0.6, ls="--", label=f"+- e_max = {e_max:g} mm")
    ax.set_xlabel("error e [mm]")
    ax.set_ylabel("k_nl(e)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_controllers(path, Ts: float, runs: dict, distance: float, title: str) -> None:
    """Step responses of several controllers at one distance, as the paper's Figure 8."""
    fig, (ax_y, ax_u) = _step_figure()
    t_end = 1.0
    for name, results in runs.items():
        row = next(r for r in results if r["distance_mm"] == distance)
        y = np.asarray(row["y_mm"])
        t = np.arange(y.size) * Ts
        ax_y.plot(t, y, label=name)
        ax_u.plot(t, row["u_pwm"], lw=0.8)
        if row["settling_time_s"] is not None:
            t_end = max(t_end, row["settling_time_s"])
    ax_y.axhline(distance, color="k", lw=0.6, ls="--")
    ax_y.set_xlim(0, min(t.max(), 1.5 * t_end + 0.5))
    _finish_step_figure(fig, ax_y, ax_u, path, title)


def plot_identification(path, Ts: float, u, y, y_sim, title: str) -> None:
    """Measured (physics plant) against simulated (identified model) output, over the input."""
    t = np.arange(len(u)) * Ts
    fig, (ax_y, ax_u) = _step_figure()
    ax_y.plot(t, y, color="tab:blue", lw=1.2, label="physics plant (measured)")
    ax_y.plot(t, y_sim, color="tab:orange", lw=1.0, label="identified ARX(3), simulated")
    ax_u.step(t, u, where="post", color="k", lw=0.8)
    _finish_step_figure(fig, ax_y, ax_u, path, title)


def plot_compare(path, t, r, y_meas, u_meas, y_sim, u_sim, title: str) -> None:
    """A measured step response over the simulated one, the valve commands, and the position error."""
    fig, (ax_y, ax_u, ax_e) = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True,
                                          gridspec_kw={"height_ratios": [3, 1.4, 1.4]})
    ax_y.plot(t, r, color="0.5", lw=0.8, ls="--", label="reference")
    ax_y.plot(t, y_meas, color="tab:blue", lw=1.2, label="measured")
    ax_y.plot(t, y_sim, color="tab:orange", lw=1.0, label="simulated")
    ax_u.step(t, u_meas, where="post", color="tab:blue", lw=0.8, label="measured")
    ax_u.step(t, u_sim, where="post", color="tab:orange", lw=0.8, label="simulated")
    ax_u.legend(loc="upper right", fontsize=8)
    ax_e.plot(t, np.asarray(y_meas) - np.asarray(y_sim), color="k", lw=0.8)
    ax_e.set_ylabel("measured - simulated [mm]")
    ax_e.set_xlabel("time [s]")
    ax_e.grid(alpha=0.3)
    ax_y.set_ylabel("position y [mm]")
    ax_y.set_title(title)
    ax_y.legend(loc="lower right")
    ax_y.grid(alpha=0.3)
    ax_u.set_ylabel("u [PWM counts]")
    ax_u.grid(alpha=0.3)
    _save(fig, path)


def plot_calibration_trajectory(path, t, r, y_meas, y_before, y_after, title: str) -> None:
    """A logged step response over its simulation before and after a calibration, and both errors."""
    fig, (ax_y, ax_e) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1.5]})
    ax_y.plot(t, r, color="0.5", lw=0.8, ls="--", label="reference")
    ax_y.plot(t, y_meas, color="tab:blue", lw=1.4, label="measured")
    ax_y.plot(t, y_before, color="tab:red", lw=0.9, ls=":", label="simulated, config as given")
    ax_y.plot(t, y_after, color="tab:orange", lw=1.0, label="simulated, calibrated")
    ax_e.plot(t, np.asarray(y_meas) - np.asarray(y_before), color="tab:red", lw=0.8, ls=":", label="as given")
    ax_e.plot(t, np.asarray(y_meas) - np.asarray(y_after), color="tab:orange", lw=0.9, label="calibrated")
    ax_e.set_ylabel("measured - simulated [mm]")
    ax_e.set_xlabel("time [s]")
    ax_e.legend(loc="upper right", fontsize=8)
    ax_e.grid(alpha=0.3)
    ax_y.set_ylabel("position y [mm]")
    ax_y.set_title(title)
    ax_y.legend(loc="best", fontsize=8)
    ax_y.grid(alpha=0.3)
    _save(fig, path)
