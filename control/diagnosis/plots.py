"""Plots that let a user see the effect before reading its name (matplotlib, no display needed).

Four PNG files, one panel per actuator:

- ``residual_vs_time.png`` — the held-out joint residual of the nominal model and of the extended one;
- ``residual_vs_velocity.png`` — nominal residual against the commanded velocity (a gain is a slope,
  a deadband a step at zero speed, a delay a slope too but only while the speed changes);
- ``residual_at_reversals.png`` — nominal residual around each reversal of the command, signed by the
  new direction, with the mean (a backlash is a step of its size, a delay or a lag a short spike);
- ``xcorr_vs_lag.png`` — cross-correlation of commanded and measured joint velocity against lag
  (the peak sits at the delay or at the lag's time constant).

The ``Figure`` objects are drawn by the Agg canvas directly: no pyplot state, no GUI backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from jointfree.control.diagnosis.replay import velocity_xcorr
from jointfree.control.diagnosis.report import Diagnosis

MM = 1e3


def _axes(n: int, title: str) -> tuple[Figure, list]:
    fig = Figure(figsize=(9, 1.8 * n + 0.8), layout="constrained")
    axs = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0].tolist()
    fig.suptitle(title)
    return fig, axs


def plot_residual_vs_time(dg: Diagnosis, path: Path) -> Path:
    rp, m = dg.replay, dg.model
    fig, axs = _axes(rp.n, f"{rp.robot.name}: held-out joint residual (window means removed)")
    for j, ax in enumerate(axs):
        ax.plot(rp.t_pose_s, m.heldout_before[:, j] * MM, ".", ms=1.5, color="tab:red", label="nominal")
        ax.plot(rp.t_pose_s, m.heldout_after[:, j] * MM, ".", ms=1.5, color="tab:blue", label="extended")
        ax.set_ylabel(f"act {j + 1} [mm]")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", markerscale=6, fontsize="small")
    axs[-1].set_xlabel("t [s]")
    fig.savefig(path, dpi=90)
    return path


def plot_residual_vs_velocity(dg: Diagnosis, path: Path) -> Path:
    rp, m = dg.replay, dg.model
    c = rp.commands_at_poses()
    fig = Figure(figsize=(9, 1.8 * rp.n + 0.8), layout="constrained")
    axs = fig.subplots(rp.n, 1, squeeze=False)[:, 0]
    fig.suptitle("nominal residual vs commanded joint velocity")
    for j, ax in enumerate(axs):
        ax.plot(c[:, j] * MM, m.heldout_before[:, j] * MM, ".", ms=1.5, color="tab:red")
        ax.set_ylabel(f"act {j + 1} [mm]")
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("commanded velocity [mm/s or mrad/s]")
    fig.savefig(path, dpi=90)
    return path


def reversal_times(t_s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Times (r,) where the commanded velocity c (m,) changes sign (dwells at zero are skipped)."""
    s = np.sign(c)
    nz = np.flatnonzero(s != 0)
    if nz.size < 2:
        return np.zeros(0)
    rev = nz[1:][s[nz[1:]] != s[nz[:-1]]]
    return np.asarray(t_s[rev])


def plot_residual_at_reversals(
    dg: Diagnosis, path: Path, before_s: float = 0.3, after_s: float = 0.8
) -> Path:
    rp, m = dg.replay, dg.model
    fig, axs = _axes(rp.n, "nominal residual around command reversals (signed by the new direction)")
    edges = np.linspace(-before_s, after_s, 45)
    for j, ax in enumerate(axs):
        t_rev = reversal_times(rp.t_sim_s, rp.c_sim[:, j])
        acc: list[np.ndarray] = []
        for tr in t_rev:
            sel = (rp.t_pose_s >= tr - before_s) & (rp.t_pose_s <= tr + after_s)
            if not np.any(sel):
                continue
            direction = float(np.sign(rp.c_sim[np.searchsorted(rp.t_sim_s, tr), j]))
            rel = rp.t_pose_s[sel] - tr
            y = direction * m.heldout_before[sel, j]
            ax.plot(rel, y * MM, color="tab:red", alpha=0.08, lw=0.7)
            acc.append(np.column_stack([rel, y]))
        if acc:
            allp = np.vstack(acc)
            b = np.digitize(allp[:, 0], edges)
            mean = [allp[b == i, 1].mean() if np.any(b == i) else np.nan for i in range(1, edges.size)]
            ax.plot(0.5 * (edges[1:] + edges[:-1]), np.array(mean) * MM, color="k", lw=1.5, label="mean")
        ax.axvline(0.0, color="gray", lw=0.8)
        ax.set_ylabel(f"act {j + 1} [mm]")
        ax.set_title(f"{len(t_rev)} reversals", fontsize="small", loc="right")
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("time since reversal [s]")
    fig.savefig(path, dpi=90)
    return path


def plot_xcorr(dg: Diagnosis, path: Path) -> Path:
    rp = dg.replay
    lags, corr = velocity_xcorr(rp.t_pose_s, rp.q_meas, rp.t_sim_s, rp.c_sim, max_s=0.3)
    fig, axs = _axes(rp.n, "cross-correlation of commanded and measured joint velocity")
    for j, ax in enumerate(axs):
        ax.plot(lags * 1e3, corr[:, j], color="tab:green")
        k = int(np.argmax(corr[:, j]))
        ax.axvline(lags[k] * 1e3, color="k", lw=0.8)
        ax.set_title(f"peak at {lags[k] * 1e3:.0f} ms", fontsize="small", loc="right")
        ax.set_ylabel(f"act {j + 1}")
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("lag [ms] (positive: motion follows the command)")
    fig.savefig(path, dpi=90)
    return path


def write_plots(dg: Diagnosis, folder: str | Path) -> list[Path]:
    """Write the four plots into ``folder`` (created); returns their paths."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_residual_vs_time(dg, out / "residual_vs_time.png"),
        plot_residual_vs_velocity(dg, out / "residual_vs_velocity.png"),
        plot_residual_at_reversals(dg, out / "residual_at_reversals.png"),
        plot_xcorr(dg, out / "xcorr_vs_lag.png"),
    ]
