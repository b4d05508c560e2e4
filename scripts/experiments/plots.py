"""Figures of the paper reproduction (Figs. 1, 2, 4, 5), drawn with matplotlib's Agg backend.

Each function takes the rows of one scenario from :func:`experiments.paper.run_all` and returns a
:class:`matplotlib.figure.Figure`; :func:`save_figure` writes it atomically. Only the paper's rows
(``RunSpec.paper``) are drawn, so every ESOR-QP curve uses the paper's margin mode
(``steady_state``, Lemma 1 at T = 1e-4 s); the titles say so.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")  # files only; never open a window, even where a display exists

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from experiments.paper import PHI_LIMIT, RunResult
from shields._io import write_atomic

__all__ = ["FIGURE_FILES", "fig1_acc", "fig2_acc_h", "fig4_segway", "fig5_segway_h", "save_figure"]

#: File names of the four figures.
FIGURE_FILES: dict[str, str] = {
    "fig1": "fig1_acc_speed_input.png",
    "fig2": "fig2_acc_h.png",
    "fig4": "fig4_segway_p_phi.png",
    "fig5": "fig5_segway_h.png",
}
#: One colour and line style per method, the same in every figure.
_STYLE: dict[str, dict[str, object]] = {
    "oracle": {"color": "black", "linestyle": "-", "linewidth": 2.2},
    "nominal": {"color": "tab:red", "linestyle": "-", "linewidth": 1.6},
    "ar": {"color": "tab:orange", "linestyle": "-", "linewidth": 1.6},
    "esor": {"color": "tab:blue", "linestyle": "-", "linewidth": 1.6},
    "dob": {"color": "tab:green", "linestyle": "--", "linewidth": 1.6},
}


def _paper_rows(rows: Mapping[str, RunResult]) -> list[RunResult]:
    return [r for r in rows.values() if r.spec.paper]


def _margin_title(runs: list[RunResult]) -> str:
    """The ESOR rows' margin mode, for the figure title."""
    notes = sorted({r.margin for r in runs if r.spec.method == "esor"})
    return "ESOR-QP margin: " + "; ".join(notes) if notes else "no ESOR-QP row"


def _style(res: RunResult) -> dict[str, object]:
    return dict(_STYLE.get(res.spec.method, {}))


def fig1_acc(rows: Mapping[str, RunResult]) -> Figure:
    """Fig. 1: lead and ego speeds [m/s], ``v_d`` dotted; input [fraction of m g], limits dashed."""
    fig, (ax_v, ax_u) = plt.subplots(2, 1, figsize=(8.0, 6.4), sharex=True)
    runs = _paper_rows(rows)
    first = runs[0]
    t = first.rollout.t
    ax_v.plot(t, first.rollout.disturbance[:, 1], color="tab:purple", linewidth=1.4, label="lead")
    for res in runs:
        ax_v.plot(res.rollout.t, res.rollout.state[:, 0], label=res.spec.label, **_style(res))
    ax_v.axhline(first.target, color="black", linestyle=":", linewidth=1.2, label="$v_d$")
    ax_v.set_ylabel("speed [m/s]")
    # Headroom above v_d keeps the legend clear of the curves and of the dotted line.
    ax_v.set_ylim(13.0, 27.0)
    ax_v.legend(loc="upper right", ncol=3, fontsize=9)
    ax_v.grid(alpha=0.3)
    prm = first.params
    mg = prm.m * prm.g  # the paper plots the input as a fraction of the weight m g [N]
    for res in runs:
        ax_u.plot(res.rollout.t, res.rollout.u / mg, label=res.spec.label, **_style(res))
    for lim in (prm.u_max_g, -prm.u_max_g):
        ax_u.axhline(lim, color="black", linestyle="--", linewidth=1.2)
    ax_u.set_ylim(-1.2 * prm.u_max_g, 1.2 * prm.u_max_g)
    ax_u.set_ylabel("input u / (m g) [-]")
    ax_u.set_xlabel("time t [s]")
    ax_u.text(
        0.005, prm.u_max_g, " input limits", va="bottom", transform=ax_u.get_yaxis_transform()
    )
    ax_u.grid(alpha=0.3)
    fig.suptitle(f"ACC, lead speed measured: CLF-CBF-QPs\n({_margin_title(runs)})", fontsize=11)
    fig.tight_layout()
    return fig


def fig2_acc_h(rows: Mapping[str, RunResult]) -> Figure:
    """Fig. 2: ``h = D - tau_d v_f`` [m] per method; the right panel zooms on the end."""
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(10.0, 4.4), gridspec_kw={"width_ratios": [3, 2]})
    runs = _paper_rows(rows)
    for res in runs:
        ax.plot(res.rollout.t, res.rollout.h, label=res.spec.label, **_style(res))
        zoom.plot(res.rollout.t, res.rollout.h, label=res.spec.label, **_style(res))
    t_end = float(runs[0].rollout.t[-1])
    t0 = round(0.5 * t_end)
    late = np.concatenate([r.rollout.h[r.rollout.t >= t0] for r in runs])
    for a in (ax, zoom):
        a.axhline(0.0, color="black", linewidth=1.0)
        a.grid(alpha=0.3)
        a.set_xlabel("time t [s]")
    ax.set_ylabel("safety function h [m]")
    ax.legend(fontsize=9)
    ax.set_title("h = D - $\\tau_d$ $v_f$", fontsize=10)
    zoom.set_xlim(t0, t_end)
    zoom.set_ylim(-0.05 * float(late.max()), 1.05 * float(late.max()))
    zoom.set_title(f"zoom, t >= {t0:g} s (h = 0 is the boundary)", fontsize=10)
    fig.suptitle(f"ACC safety function ({_margin_title(runs)})", fontsize=11)
    fig.tight_layout()
    return fig


def fig4_segway(rows: Mapping[str, RunResult]) -> Figure:
    """Fig. 4: wheel position p [m] with ``p_d`` dotted; pitch phi [rad] with its limits dashed."""
    fig, (ax_p, ax_f) = plt.subplots(2, 1, figsize=(8.0, 6.4), sharex=True)
    runs = _paper_rows(rows)
    for res in runs:
        ax_p.plot(res.rollout.t, res.rollout.state[:, 0], label=res.spec.label, **_style(res))
        ax_f.plot(res.rollout.t, res.rollout.state[:, 1], label=res.spec.label, **_style(res))
    ax_p.axhline(runs[0].target, color="black", linestyle=":", linewidth=1.2, label="$p_d$")
    ax_p.set_ylabel("wheel position p [m]")
    ax_p.legend(fontsize=9, ncol=2)
    ax_p.grid(alpha=0.3)
    for lim in (PHI_LIMIT, -PHI_LIMIT):
        ax_f.axhline(lim, color="black", linestyle="--", linewidth=1.2)
    ax_f.text(
        0.01, PHI_LIMIT, " $\\pm\\sqrt{\\pi/10}$", va="bottom", transform=ax_f.get_yaxis_transform()
    )
    ax_f.set_ylim(-1.25 * PHI_LIMIT, 1.25 * PHI_LIMIT)
    ax_f.set_ylabel("pitch $\\varphi$ [rad]")
    ax_f.set_xlabel("time t [s]")
    ax_f.grid(alpha=0.3)
    fig.suptitle(
        f"Segway, nominal law k(x) behind CBF-QPs, viability backup off\n({_margin_title(runs)})",
        fontsize=11,
    )
    fig.tight_layout()
    return fig


def fig5_segway_h(rows: Mapping[str, RunResult]) -> Figure:
    """Fig. 5: ``h = pi/10 - phi^2`` [rad^2] per method, with the boundary h = 0."""
    fig, ax = plt.subplots(figsize=(8.0, 4.8))
    runs = _paper_rows(rows)
    for res in runs:
        ax.plot(res.rollout.t, res.rollout.h, label=res.spec.label, **_style(res))
    ax.axhline(0.0, color="black", linewidth=1.0)
    ax.set_ylabel("safety function h [rad$^2$]")
    ax.set_xlabel("time t [s]")
    # Below the axes: the curves' peaks reach h = pi/10 all along the episode.
    ax.legend(fontsize=9, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    ax.grid(alpha=0.3)
    ax.set_title(
        f"Segway safety function h = $\\pi$/10 - $\\varphi^2$\n({_margin_title(runs)})", fontsize=11
    )
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 130) -> None:
    """Render ``fig`` to PNG in memory, write it atomically to ``path``, and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    write_atomic(path, buf.getvalue())
