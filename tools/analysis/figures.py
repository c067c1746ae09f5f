"""The paper's Figures 3-27 from the run logs, one PNG each (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.system import schema as ls  # noqa: E402

# Figure number -> (scenario, kind, caption). Captions are the paper's.
FIGURES = {
    3: (1, "alpha", "Angle of attack in Scenario 1"),
    4: (1, "error", "Angle of attack tracking errors in Scenario 1"),
    5: (1, "elevator", "Elevator deflection in Scenario 1"),
    6: (2, "alpha", "Angle of attack in Scenario 2"),
    7: (2, "error", "Angle of attack tracking errors in Scenario 2"),
    8: (2, "elevator", "Elevator deflection in Scenario 2"),
    9: (2, "d_alpha", "d_alpha and its estimation in Scenario 2"),
    10: (2, "d_omega", "d_omega_z and its estimation in Scenario 2"),
    11: (3, "alpha", "Angle of attack in Scenario 3"),
    12: (3, "error", "Angle of attack tracking errors in Scenario 3"),
    13: (3, "elevator", "Elevator deflection in Scenario 3"),
    14: (3, "d_alpha_err", "Estimation errors of d_alpha in Scenario 3"),
    15: (3, "d_omega_err", "Estimation errors of d_omega_z in Scenario 3"),
    16: (4, "forces", "Additional forces and moments during morphing process in Scenario 4"),
    17: (4, "alpha", "Angle of attack in Scenario 4"),
    18: (4, "error", "Angle of attack tracking errors in Scenario 4"),
    19: (4, "elevator", "Elevator deflection in Scenario 4"),
    20: (4, "d_alpha_err", "Estimation errors of d_alpha in Scenario 4"),
    21: (4, "d_omega_err", "Estimation errors of d_omega_z in Scenario 4"),
    22: (5, "forces", "Additional forces and moments during morphing process in Scenario 5"),
    23: (5, "alpha", "Angle of attack in Scenario 5"),
    24: (5, "error", "Angle of attack tracking errors in Scenario 5"),
    25: (5, "elevator", "Elevator deflection in Scenario 5"),
    26: (5, "d_alpha_err", "Estimation errors of d_alpha in Scenario 5"),
    27: (5, "d_omega_err", "Estimation errors of d_omega_z in Scenario 5"),
}
_DEG = 180.0 / np.pi


def _label(run: dict, scenario: int) -> str:
    name = run["controller"] if scenario in (1, 2) else run["case"]
    return f"{name}, u={run['uncertainty']:+g}" if run["uncertainty"] else name


def _style(run: dict) -> str:
    return "--" if run["uncertainty"] < 0 else "-"


def _plot_runs(ax, runs, logs, scenario, kind):
    colours = {}
    for run in runs:
        log = logs[run["key"]]
        t = log[:, ls.L_T]
        key = run["controller"] if scenario in (1, 2) else run["case"]
        colour = colours.setdefault(key, f"C{len(colours)}")
        kw = dict(color=colour, linestyle=_style(run), linewidth=0.9, label=_label(run, scenario))
        if kind == "alpha":
            ax.plot(t, log[:, ls.L_ALPHA] * _DEG, **kw)
        elif kind == "error":
            ax.plot(t, (log[:, ls.L_ALPHA] - log[:, ls.L_ALPHA_REF]) * _DEG, **kw)
        elif kind == "elevator":
            ax.plot(t, log[:, ls.L_DELTA] * _DEG, **kw)
        elif kind == "d_alpha":
            ax.plot(t, log[:, ls.L_DA_HAT], **kw)
        elif kind == "d_omega":
            ax.plot(t, log[:, ls.L_DW_HAT], **kw)
        elif kind == "d_alpha_err":
            ax.plot(t, log[:, ls.L_DA] - log[:, ls.L_DA_HAT], **kw)
        elif kind == "d_omega_err":
            ax.plot(t, log[:, ls.L_DW] - log[:, ls.L_DW_HAT], **kw)
    if kind == "alpha" and runs:
        log = logs[runs[0]["key"]]
        ax.plot(log[:, ls.L_T], log[:, ls.L_ALPHA_REF] * _DEG, "k:", linewidth=1.2, label="alpha_ref")
    if kind in ("d_alpha", "d_omega") and runs:
        for run in runs:
            if run["controller"] == "fixed-time":
                log = logs[run["key"]]
                ch = ls.L_DA if kind == "d_alpha" else ls.L_DW
                ax.plot(log[:, ls.L_T], log[:, ch], "k", linestyle=_style(run), linewidth=1.4,
                        alpha=0.5, label=f"true d, u={run['uncertainty']:+g}")


_YLABEL = {"alpha": "alpha (deg)", "error": "alpha - alpha_ref (deg)", "elevator": "delta (deg)",
           "d_alpha": "d_alpha (rad/s)", "d_omega": "d_omega (rad/s^2)",
           "d_alpha_err": "d_alpha - d_alpha_hat (rad/s)", "d_omega_err": "d_omega - d_omega_hat (rad/s^2)"}


def _forces_figure(fig, runs, logs, scenario):
    axes = fig.subplots(2, 2, sharex=True)
    channels = (
        (ls.L_FSX, "F_Sx (N)"),
        (ls.L_FSY, "F_Sy (N)"),
        (ls.L_MSG, "M_SG (N m)"),
        (ls.L_MSD, "M_SD (N m)"),
    )
    for ax, (ch, name) in zip(axes.flat, channels):
        colours = {}
        for run in runs:
            log = logs[run["key"]]
            colour = colours.setdefault(run["case"], f"C{len(colours)}")
            ax.plot(log[:, ls.L_T], log[:, ch], color=colour, linestyle=_style(run), linewidth=0.9,
                    label=_label(run, scenario))
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=6)


def make_figures(out_dir: Path, scenarios: dict[str, list[dict]], logs: dict[str, np.ndarray]) -> list[Path]:
    """Write figNN.png for every figure whose scenario was flown; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for number, (scenario, kind, caption) in FIGURES.items():
        runs = scenarios.get(str(scenario))
        if not runs:
            continue
        fig = plt.figure(figsize=(8, 5) if kind == "forces" else (7, 4), dpi=110)
        if kind == "forces":
            _forces_figure(fig, runs, logs, scenario)
        else:
            ax = fig.add_subplot(1, 1, 1)
            _plot_runs(ax, runs, logs, scenario, kind)
            ax.set_xlabel("t (s)")
            ax.set_ylabel(_YLABEL[kind])
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, ncol=2)
        fig.suptitle(f"Figure {number}. {caption}", fontsize=10)
        fig.tight_layout()
        path = out_dir / f"fig{number:02d}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths
