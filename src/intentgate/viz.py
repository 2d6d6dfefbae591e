"""Pictures: divergence timelines and bird's-eye corridor views (PNG, matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .replay.harness import Experiment


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: Risk-state background colours of the timeline (and their legend labels).
RISK_COLOURS: dict[str, str] = {"green": "#2e7d32", "yellow": "#f9a825", "red": "#c62828"}


def _events(exp: Experiment, name: str, dt: float) -> list[tuple[float, str, dict]]:
    """(time s, legend label, line style) of the anchors and decision instants of one config."""
    a = exp.anchors
    ev: list[tuple[float, str, dict]] = []
    if a.t0_s is not None:
        ev.append((a.t0_s, "t0", {"color": "#1565c0", "ls": "-", "lw": 1.2}))
        ev.append((a.t0_s + dt, "first commitment after t0", {"color": "#1565c0", "ls": ":", "lw": 1.4}))
    if a.drift_onset_s is not None:
        ev.append((a.drift_onset_s, "drift onset", {"color": "#8e24aa", "ls": "-.", "lw": 1.2}))
    if a.corridor_exit_s is not None:
        ev.append((a.corridor_exit_s, "corridor exit (Baseline)", {"color": "#6d4c41", "ls": "-.", "lw": 1.2}))
    full = exp.results.get((name, "full"))
    if full and full[0].gate_cycle is not None:
        ev.append((full[0].gate_cycle * dt, "t_gate (first Red)", {"color": "#b71c1c", "ls": "-", "lw": 2.2}))
    env = exp.results.get((name, "envelope_only"))
    if env and env[0].env_cycle is not None:
        ev.append((env[0].env_cycle * dt, "t_env (envelope rejects)", {"color": "#424242", "ls": "--", "lw": 2.0}))
    return ev


#: Short names of the instants, written beside their lines in the zoom panel.
_SHORT = {"t0": "t0", "first commitment after t0": "commit", "drift onset": "drift", "corridor exit (Baseline)":
          "exit", "t_gate (first Red)": "t_gate", "t_env (envelope rejects)": "t_env"}


def _label_instants(ax, events: list[tuple[float, str, dict]]) -> None:  # noqa: ANN001
    """Write the short names of the instants at the top of a zoom panel; coinciding ones share a label."""
    groups: dict[int, list[str]] = {}
    for x, label, _ in events:
        groups.setdefault(round(x * 1000), []).append(_SHORT.get(label, label))
    for ms, names in groups.items():
        ax.text(ms / 1000, 0.97, " = ".join(names), transform=ax.get_xaxis_transform(), rotation=90,
                ha="right", va="top", fontsize=6.5, color="#212121",
                bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7})


def plot_timeline(exp: Experiment, configs: list[str], path: Path, dt: float = 0.1,
                  thresholds: dict[str, tuple[float, float]] | None = None, zoom_s: float = 0.8) -> Path:
    """s̄_t per config (Full arm) with θ lines, t0, first commitment, t_gate, t_env.

    Each config gets a row of two panels: the whole replay (left) and a zoom of ``zoom_s`` s either
    side of t0 (right, one tick per cycle) where the instants that lie within a few cycles of each
    other are told apart. One legend for the figure, the Green / Yellow / Red background included.
    """
    plt = _plt()
    from matplotlib.patches import Patch

    configs = [c for c in configs if exp.results.get((c, "full"))]
    n = max(1, len(configs))
    fig, axes = plt.subplots(n, 2, figsize=(11, 2.3 * n + 1.3), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 1.0]})
    a = exp.anchors
    handles: dict[str, object] = {}
    for row, name in enumerate(configs):
        r = exp.results[(name, "full")][0]
        t = [k * dt for k in range(len(r.s_bar))]
        top = max(1.0, max(r.s_bar) * 1.1)
        for col, ax in enumerate(axes[row]):
            for k, risk in enumerate(r.risk):
                if risk in RISK_COLOURS:
                    ax.axvspan(k * dt, (k + 1) * dt, color=RISK_COLOURS[risk], alpha=0.14, lw=0)
            (ln,) = ax.step(t, r.s_bar, where="post", color="k", lw=1.5)
            handles.setdefault("s̄ (Full arm)", ln)
            if thresholds and name in thresholds:
                on, off = thresholds[name]
                h1 = ax.axhline(on, color="#c62828", ls="--", lw=1)
                h2 = ax.axhline(off, color="#f9a825", ls=":", lw=1.2)
                handles.setdefault("θ_on (Red)", h1)
                handles.setdefault("θ_off (Yellow / release)", h2)
            events = _events(exp, name, dt)
            for x, label, style in events:
                h = ax.axvline(x, **style)
                handles.setdefault(label, h)
            ax.set_ylim(0, top)
            if col == 0:
                ax.set_ylabel(f"{name}\ns̄")
                ax.set_xlim(0, t[-1] + dt)
                if a.t0_s is not None:
                    zb = ax.axvspan(a.t0_s - zoom_s, a.t0_s + zoom_s, ymin=0.95, ymax=1.0, color="#1565c0",
                                    alpha=0.5, lw=0)
                    handles.setdefault("zoomed window (right)", zb)
            else:
                first_red = next((k for k, v in enumerate(r.risk) if v == "red"), None)
                centre = a.t0_s if a.t0_s is not None else (first_red * dt if first_red is not None else None)
                if centre is None:  # no t0 and never Red: nothing to zoom on
                    ax.set_axis_off()
                    ax.text(0.5, 0.5, "no t0 and no Red cycle:\nnothing to zoom on", ha="center", va="center",
                            fontsize=8, transform=ax.transAxes)
                    continue
                ax.set_xlim(centre - zoom_s, centre + zoom_s)
                ticks = [centre + i * dt for i in range(-int(zoom_s / dt), int(zoom_s / dt) + 1)]
                ax.set_xticks(ticks)
                ax.set_xticklabels([f"{(x - centre) * 1e3:+.0f}" if i % 2 == 0 else "" for i, x in enumerate(ticks)],
                                   fontsize=7)
                ax.grid(axis="x", color="#9e9e9e", lw=0.4, alpha=0.6)
                _label_instants(ax, events)
                ax.set_yticklabels([])
                if row == 0:
                    what = "t0" if a.t0_s is not None else "the first Red (no t0)"
                    ax.set_title(f"zoom around {what}, one tick per cycle", fontsize=8)
            if row < n - 1:
                ax.tick_params(labelbottom=col == 1)
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("ms after t0" if a.t0_s is not None else "ms after the first Red")
    for risk_name, c in RISK_COLOURS.items():
        handles[f"{risk_name.capitalize()} (risk state)"] = Patch(color=c, alpha=0.3)
    fig.legend(list(handles.values()), list(handles.keys()), loc="lower center", ncol=5, fontsize=7.5,
               frameon=False, bbox_to_anchor=(0.5, 0.005))
    fig.suptitle(f"{exp.scenario}: smoothed divergence s̄ of the Full arm ({exp.model_id})", fontsize=10)
    legend_rows = (len(handles) + 4) // 5
    fig_h = fig.get_size_inches()[1]
    fig.tight_layout(rect=(0, (0.17 * legend_rows + 0.15) / fig_h, 1, 1 - 0.35 / fig_h))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_birdseye(exp: Experiment, config: str, path: Path, half_width: float, lane_width: float,
                  speed: float | None = None, perceived: tuple[tuple[float, float], ...] = ()) -> Path:
    """Bird's-eye corridor view: Baseline vs gated (Full) executed trajectories along the road.

    Args:
        speed: m/s, ego speed to turn time into distance along the road (None: plot against time).
        perceived: (t, y) samples of the perceived lane centre, drawn dashed to show the disturbance.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 3.4))
    base = exp.results[(config, "baseline")][0]
    full = exp.results[(config, "full")][0]
    scale = speed if speed else 1.0
    t_lo = (exp.anchors.t0_s - 1.5) if exp.anchors.t0_s is not None else base.executed_t[0]
    t_hi = (exp.anchors.t0_s + 2.5) if exp.anchors.t0_s is not None else base.executed_t[-1]
    ax.set_facecolor("#7cb342")  # verge
    ax.axhspan(-lane_width / 2, lane_width * 1.5, color="#616161", zorder=0)  # two-lane carriageway
    ax.axhspan(-half_width, half_width, color="#90caf9", alpha=0.35, zorder=1, label="corridor")
    ax.axhline(lane_width / 2, color="#fbc02d", lw=2, ls=(0, (6, 4)), zorder=2, label="centre line")
    for yl in (-lane_width / 2, lane_width * 1.5):
        ax.axhline(yl, color="w", lw=2, zorder=2)
    if perceived:
        pt, py = zip(*perceived, strict=True)
        ax.step([t * scale for t in pt], py, where="post", color="#ff7043", lw=1.2, ls="--", zorder=3,
                label="perceived lane centre")
    for name, r, c in (("Baseline", base, "#c62828"), ("Full (gated)", full, "#0d47a1")):
        ax.plot([t * scale for t in r.executed_t], r.executed_y, color=c, lw=2.5, label=name, zorder=4)
    a = exp.anchors
    if a.t0_s is not None:
        ax.axvline(a.t0_s * scale, color="k", lw=1, label="t0", zorder=5)
    if full.gate_cycle is not None:
        ax.axvline(full.gate_cycle * 0.1 * scale, color="#0d47a1", lw=1, ls="--", label="t_gate", zorder=5)
    if a.corridor_exit_s is not None:
        ax.axvline(a.corridor_exit_s * scale, color="#c62828", lw=1, ls=":", label="corridor exit", zorder=5)
    ax.set_xlim(t_lo * scale, t_hi * scale)
    ax.set_ylim(-lane_width, lane_width * 2)
    ax.set_xlabel("distance along the road (m)" if speed else "t (s)")
    ax.set_ylabel("lateral y (m, + left)")
    ax.legend(fontsize=7, loc="lower left", ncol=5, framealpha=0.9)
    ax.set_title(f"{exp.scenario} [{config}]: bird's-eye corridor, Baseline vs gated", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
