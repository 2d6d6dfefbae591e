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


def plot_timeline(exp: Experiment, configs: list[str], path: Path, dt: float = 0.1,
                  thresholds: dict[str, tuple[float, float]] | None = None) -> Path:
    """s̄_t per config (Full arm) with θ lines, t0, first commitment, t_gate, t_env."""
    plt = _plt()
    fig, axes = plt.subplots(len(configs), 1, figsize=(8, 2.6 * len(configs)), sharex=True, squeeze=False)
    a = exp.anchors
    for ax, name in zip(axes[:, 0], configs, strict=True):
        runs = exp.results.get((name, "full"))
        if not runs:
            continue
        r = runs[0]
        t = [k * dt for k in range(len(r.s_bar))]
        ax.plot(t, r.s_bar, color="k", lw=1.5, label="s̄ (full)")
        colors = {"green": "#2e7d32", "yellow": "#f9a825", "red": "#c62828"}
        for k, risk in enumerate(r.risk):
            ax.axvspan(k * dt, (k + 1) * dt, color=colors[risk], alpha=0.12, lw=0)
        if thresholds and name in thresholds:
            on, off = thresholds[name]
            ax.axhline(on, color="#c62828", ls="--", lw=1, label=f"θ_on={on:.2f}")
            ax.axhline(off, color="#f9a825", ls=":", lw=1, label=f"θ_off={off:.2f}")
        if a.t0_s is not None:
            ax.axvline(a.t0_s, color="b", lw=1, label="t0")
            ax.axvline(a.t0_s + dt, color="b", ls=":", lw=1, label="first commitment after t0")
        if a.drift_onset_s is not None:
            ax.axvline(a.drift_onset_s, color="m", ls="-.", lw=1, label="drift onset")
        if a.corridor_exit_s is not None:
            ax.axvline(a.corridor_exit_s, color="brown", ls="-.", lw=1, label="corridor exit (Baseline)")
        if r.gate_cycle is not None:
            ax.axvline(r.gate_cycle * dt, color="#c62828", lw=2, label="t_gate")
        env = exp.results.get((name, "envelope_only"))
        if env and env[0].env_cycle is not None:
            ax.axvline(env[0].env_cycle * dt, color="gray", lw=2, ls="--", label="t_env")
        ax.set_ylabel(f"{name}: s̄")
        ax.set_ylim(0, max(1.0, max(r.s_bar) * 1.1))
        ax.legend(fontsize=6, loc="upper left", ncol=3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(f"{exp.scenario}: smoothed divergence ({exp.model_id})", fontsize=9)
    fig.tight_layout()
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
