"""Write the evidence report: ``index.md`` and a self-contained ``index.html`` (figures inlined).

The page is a list of blocks (heading, paragraph, table, figure) rendered twice, once as Markdown
(figures as files under ``fig/``) and once as HTML (figures as base64 PNG). Every table that has a
published counterpart carries the paper's number beside ours.
"""

from __future__ import annotations

import base64
import csv
import html
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..config import get_config
from . import paper
from .config import PRIMARY_CONFIG
from .faults import GATE_FREE, red_at_t0
from .run import Evaluation, clean_summaries, config_label, fi_summary, triggers_of

Block = tuple[Any, ...]


def _f(v: Any, digits: int = 3, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v * 100:.1f}%" if pct else f"{v:.{digits}f}"
    return str(v)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fig_roc(ev: Evaluation, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    colors = {"full": "k", "d_only": "tab:blue", "conf_only": "tab:orange", "geometry_only": "tab:green",
              "fused": "tab:purple"}
    for (v, e), pts in ev.sweeps.items():
        xs = [p.fp for p in pts]
        ys = [p.detection for p in pts]
        ax.plot(xs, ys, color=colors.get(v, "gray"), ls="-" if e == "deployed" else "--", lw=1.3,
                marker=".", ms=3, label=f"{v} ({e})")
    for (v, matched), (_, det, fp, _, _) in paper.ANTICIPATION.items():
        ax.scatter([fp], [det], color=colors.get(v, "gray"), marker="*" if matched else "x", s=60, zorder=5)
    ax.plot([0, 1], [0, 1], color="gray", lw=0.6, ls=":")
    ax.set_xlabel("false-positive rate (negative tracks flagged)")
    ax.set_ylabel("detection (positive tracks flagged)")
    ax.set_title(f"θ sweep per score variant ({ev.model_id}); x/* = paper best/matched", fontsize=8)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fig_hist(series: dict[str, list[float]], xlabel: str, title: str, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    vals = [v for s in series.values() for v in s]
    if vals:
        lo, hi = min(vals), max(vals)
        bins = max(5, min(40, int((hi - lo) / 100) + 1)) if hi > lo else 5
        for name, s in series.items():
            if s:
                ax.hist(s, bins=bins, range=(lo, hi if hi > lo else lo + 1), alpha=0.5, label=f"{name} (n={len(s)})")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no values", ha="center", transform=ax.transAxes)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("cases")
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fig_reliability(ev: Evaluation, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    r = ev.reliability
    pts = [(c, a, n) for c, a, n in zip(r["conf"], r["acc"], r["count"], strict=True) if n]
    if pts:
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"{ev.model_id}")
    ax.plot([0, 1], [0, 1], "k:", lw=0.8)
    ece = r.get("ece", [float("nan")])[0]
    ax.set_title(f"reliability on val windows, ECE {ece:.3f} (paper 0.008)", fontsize=8)
    ax.set_xlabel("confidence c_t")
    ax.set_ylabel("accuracy")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _case_figs(ev: Evaluation, figdir: Path) -> list[Block]:
    """Timelines and bird's-eye views of the best, the worst and a false-trigger case (re-replayed)."""
    from ..data.config import CorpusConfig
    from ..data.features import scene_features
    from ..data.readers import get_reader
    from ..replay.harness import run_experiment
    from ..viz import plot_birdseye, plot_timeline
    from .cases import build_cases, uninjected
    from .config import EvalConfig

    model = ev.extra.get("model")
    if model is None or not ev.cases:
        return []
    dt = 0.1
    choices: list[tuple[str, Any, bool]] = []
    exits = [c for c in ev.cases if (b := c.run(GATE_FREE, "baseline", True)) and b.exited]

    def lead(c: Any) -> float:
        r, b = c.run(PRIMARY_CONFIG, "full", True), c.run(GATE_FREE, "baseline", True)
        if r is None or b is None or r.gate_cycle is None or b.exit_cycle is None:
            return -1e9
        return (b.exit_cycle - r.gate_cycle) * dt * 1e3 - (1e6 if r.exited else 0.0) - \
            (1e5 if red_at_t0(c, r, dt) else 0.0)  # Red already up at t0: not a detection

    if exits:
        ranked = sorted(exits, key=lambda c: (lead(c), c.key))
        choices.append(("best", ranked[-1], True))
        choices.append(("worst", ranked[0], True))
    ft = [c for c in ev.cases if (r := c.run(PRIMARY_CONFIG, "full", False)) is not None and r.any_red]
    if ft:
        choices.append(("false trigger (uninjected control)", sorted(ft, key=lambda c: c.key)[0], False))
    blocks: list[Block] = []
    ccfg, ec = CorpusConfig(), EvalConfig()
    import contextlib
    import io

    for tag, res, injected in choices:
        item = ev.scene_items.get(res.scene_id)
        if item is None:
            continue
        with contextlib.redirect_stdout(io.StringIO()):
            scenes = get_reader(item[0]).read(item[1], ccfg)
        sc = next((s for s in scenes if s.scene_id == res.scene_id), None)
        if sc is None:
            continue
        f = scene_features(sc, ccfg)
        cases, _ = build_cases(sc, f, [i for i in ev.extra.get("interactions", {}).get(res.scene_id, [])
                                       if f"{i.scene_id}|{i.agent_id}|{i.kind}|{int(round(i.t0 * 1000))}" == res.key],
                               ccfg, ec.injection)
        if not cases:
            continue
        case = cases[0] if injected else uninjected(cases[0])
        exp = run_experiment(case, [get_config(c) for c in ec.configs], model, replays=1)
        slug = tag.split()[0].replace("/", "_")
        th = {c: (get_config(c).gate.theta_on, get_config(c).gate.theta_off) for c in ec.configs}
        p1 = plot_timeline(exp, list(ec.configs), figdir / f"case_{slug}_timeline.png", thresholds=th)
        perceived = tuple((fr.t, fr.lane_center_offset) for fr in case.frames)
        p2 = plot_birdseye(exp, PRIMARY_CONFIG, figdir / f"case_{slug}_birdseye.png", half_width=1.7,
                           lane_width=ec.injection.lane_width_m, speed=case.ego_speed, perceived=perceived)
        blocks.append(("h3", f"{tag}: {res.key}"))
        blocks.append(("img", p1, f"{tag}: smoothed divergence per configuration ({res.source}, {res.kind})"))
        blocks.append(("img", p2, f"{tag}: bird's-eye corridor, Baseline vs Full ({PRIMARY_CONFIG})"))
    return blocks


def _speed(ev: Evaluation) -> list[Block]:
    """How long the run took and what dominated."""
    tm = ev.timings
    cpu, rep_s, mod = tm.get("items_cpu_s", 0.0), tm.get("items_replay_s", 0.0), tm.get("items_model_s", 0.0)
    rows = [[k, f"{v:.1f}"] for k, v in tm.items()]
    if ev.cache.get("from_cache"):
        rows.append(["(per-case results loaded from the cache)", str(ev.cache["from_cache"])])
    share = (f"Inside the data-file work ({cpu:.0f} CPU-s summed over workers), fault-injection replays took "
             f"{rep_s:.0f} s ({rep_s / cpu:.0%}) and the intent model {mod:.0f} s ({mod / cpu:.0%}; logits are "
             f"memoised by record text: {ev.cache.get('model_hits', 0)} hits in the main process). "
             if cpu else "All per-case results came from a cache written before the costs were recorded. ")
    return [("h2", "Speed"),
            ("p", share + f"Median wall clock per Full cycle of the main case ({PRIMARY_CONFIG}, unmemoised): "
                  f"{ev.extra.get('stats_median_compute_ms', 0.0):.2f} ms. The runs of one fault-injection case "
                  "share a step memo (the ego-relative frame, the forecast → serializer → intent part and the "
                  "planner rollout are computed once per distinct input; the gate runs per run), so what is not "
                  "the model is the per-cycle Python step of the distinct cycles."),
            ("table", ["stage", "s"], rows)]


def _fig_operating(points: Sequence[dict[str, Any]], path: Path) -> Path:
    """Held-out false triggers per minute (x) against clean-case gate-before-exit (y) per design; the paper's
    frozen points and the points calibrated on training folds marked, with their 95 % scene intervals."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    curves: dict[str, list[tuple[float, float]]] = {}
    for p in points:
        if p["calibrated_on"] == "curve" and math.isfinite(p["false_triggers_per_min"]):
            curves.setdefault(p["config"], []).append((p["false_triggers_per_min"], p["gate_before_exit"]))
    for i, (name, xy) in enumerate(sorted(curves.items())):
        xy.sort()
        best: list[tuple[float, float]] = []  # the upper envelope over the design's candidates and thresholds
        for x, y in xy:
            if not best or y > best[-1][1]:
                best.append((x, y))
        ax.step([b[0] for b in best], [b[1] for b in best], where="post", color=f"C{i}", label=f"{name} (best of "
                f"its candidates)")
        for q in points:
            if q["config"] == name and q["calibrated_on"] == "train_folds":
                (x0, x1), (y0, y1) = q["false_triggers_ci"], q["gate_before_exit_ci"]
                ax.errorbar([q["false_triggers_per_min"]], [q["gate_before_exit"]],
                            xerr=[[q["false_triggers_per_min"] - x0], [x1 - q["false_triggers_per_min"]]],
                            yerr=[[q["gate_before_exit"] - y0], [y1 - q["gate_before_exit"]]], fmt="o", color=f"C{i}",
                            ms=8, mec="k", capsize=3)
    for q in points:
        if q["calibrated_on"] == "paper":
            ax.plot([q["false_triggers_per_min"]], [q["gate_before_exit"]], "kx", ms=9)
            ax.annotate(q["config"], (q["false_triggers_per_min"], q["gate_before_exit"]), textcoords="offset points",
                        xytext=(4, -10), fontsize=8)
    ax.axvline(0.5, color="0.5", ls=":", lw=1)
    ax.axhline(0.8, color="0.5", ls=":", lw=1)
    ax.set_xscale("symlog", linthresh=0.5)
    ax.set_xlabel("held-out false triggers per nominal minute")
    ax.set_ylabel("clean-case gate before exit")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("Operating curve (o: thresholds fitted on training folds, x: the paper's)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _operating_blocks(ev: Evaluation, figdir: Path) -> list[Block]:
    op = ev.extra.get("operating")
    if not op:
        return []
    pts = op["points"]
    e = ev.extra.get("evaluation", {})
    B: list[Block] = [("h2", "Operating point on held-out scenes (docs/spec.md §9)")]
    B.append(("p", f"Intent scored {e.get('intent', '?').replace('_', ' ')} ({e.get('folds', 0)} scene folds, "
                   f"{e.get('scenes', 0)} scenes): every scene's cases and nominal minutes are scored by a model that "
                   "never saw it, and each design's thresholds are fitted on the other folds' scenes by the written "
                   "rule (maximise clean-case gate-before-exit subject to ≤ 0.5 false triggers/min), then applied to "
                   "the fold's own scenes; the held-out counts of all folds are pooled. Detection here is the first "
                   "Red of the Intent Only arm (the gate on the Baseline's path), on clean cases (control never Red, "
                   "not Red at t0)."))
    B.append(("img", _fig_operating(pts, figdir / "operating.png"),
              "operating curve: held-out false triggers per minute against clean-case gate before exit"))
    rows = []
    for q in pts:
        if q["calibrated_on"] == "curve":
            continue
        th = q["theta_on"]
        th_s = f"{th:g}" if not isinstance(th, list) else ", ".join(f"{t:g}" for t in th)
        (f0, f1), (d0, d1) = q["false_triggers_ci"], q["gate_before_exit_ci"]
        lead = q.get("min_lead_cycles", 1)
        rows.append([q["config"] + (f" (lead ≥ {lead} cycles)" if lead > 1 else ""), q["calibrated_on"], th_s,
                     f"{q['false_triggers_per_min']:.2f} ({f0:.2f}–{f1:.2f})",
                     f"{q['nominal_minutes']:.1f}", len(q["nominal_sources"]),
                     f"{q['gate_before_exit']:.3f} ({d0:.3f}–{d1:.3f})", q["clean_positive"]])
    B.append(("table", ["design", "thresholds from", "θ_on (per fold)", "false triggers/min (95 %)", "nominal min",
                        "sources", "gate before exit (95 %)", "clean exiting cases"], rows))
    for m in ev.extra.get("matched_fp", []):
        lo, hi = m["difference_ci"]
        B.append(("p", f"Matched FP (paper Table IV question): at track FP {m['fp']:.3f}, Full detects "
                       f"{m['detection_full']:.3f} and Geometry Only {m['detection_geometry']:.3f} of "
                       f"{m['positive_tracks']} positive tracks (difference {m['difference']:+.3f}, 95 % {lo} to {hi}, "
                       "each interpolated along its own θ sweep at the same FP)."))
    for key, what in (("prereg_round3", "Round 3 (preregistered before the held-out run)"),
                      ("prereg_round4", "Round 4 (round 3 with a 2-cycle repair lead; registered after round 3's "
                                        "figures on the shared corpus were read: confirmatory on other scenes only)")):
        rv = ev.extra.get(key, [])
        if rv:
            B.append(("p", what + ":"))
            B.append(("table", ["id", "criterion", "value", "verdict"],
                      [[v["id"], v["criterion"], v["value"], v["verdict"]] for v in rv]))
    with (figdir.parent / "operating_points.csv").open("w", newline="") as fh:
        keys = [k for k in pts[0] if k != "nominal_sources"] if pts else []
        w = csv.writer(fh)
        w.writerow(keys)
        for q in pts:
            w.writerow([q[k] for k in keys])
    return B


def _theta_on(cfg: str) -> float:
    from ..config import get_config

    try:
        return float(get_config(cfg).gate.theta_on)
    except KeyError:
        return float("inf")


def build_blocks(ev: Evaluation, figdir: Path) -> list[Block]:
    """Every section of the report as blocks."""
    figdir.mkdir(parents=True, exist_ok=True)
    c = ev.contract()
    fi = c["fault_injection"]
    B: list[Block] = [("h1", "intentgate evidence report")]
    B.append(("p", f"Model `{ev.model_id}`, config hash `{ev.config_hash}`, split `{ev.split}`, engine `{ev.engine}`. "
                   f"Fused score fitted on train: λ = {ev.fused.lam}, w = {ev.fused.weight}, θ_on = {ev.fused.theta} "
                   f"(val, J {ev.fused.val_j:.3f}). Timings: "
              + ", ".join(f"{k} {v:.1f} s" for k, v in ev.timings.items())
              + f". Cache: {ev.cache}."))
    B += _operating_blocks(ev, figdir)
    # main case
    rows = []
    for r in ev.main_case.rows:
        p = paper.OUTCOME.get((r.config, r.arm))
        anc = paper.ANCHORS.get(r.config) if r.arm in ("intent_only", "full") else None
        rows.append([r.config, r.arm, f"{r.exits}/{r.replays}", _f(r.repaired), _f(r.latency_ms_mean, 1),
                     "–" if p is None else f"{p[0]}/10, {'yes' if p[1] else 'no'}, {_f(p[2], 1)}",
                     _f(r.gate_after_onset_ms, 1), _f(r.gate_before_exit_ms, 1),
                     "–" if anc is None else f"+{anc[0]} / {anc[1]}", _f(r.identical_decisions)])
    B += [("h2", "Main case (paper Table I)"),
          ("table", ["cfg", "arm", "exit", "repaired", "latency after t0 ms", "paper exit, repaired, latency",
                     "gate vs onset ms", "before exit ms", "paper +after onset / before exit", "identical"], rows)]
    # fault injection
    B.append(("h2", "Fault-injection replays on real interactions (docs/spec.md §10.2; no paper counterpart)"))
    weak = fi["baseline_exit_rate"] < 0.5
    B.append(("p", f"{fi['cases']} cases from {len(fi['by_source'])} sources ({fi['by_source']}), {fi['skipped']} "
                   f"skipped. Disturbance: perceived lane centre displaced by {ev.extra.get('injection')}. "
                   + ("**The Baseline exits in fewer than half the injected cases: the injection is too weak** "
                      "(see the by-source table: slow egos cannot drift out within the disturbance)."
                      if weak else f"The Baseline exits in {fi['baseline_exit_rate']:.1%} of the injected cases.")
                   + " 'Red at t0' counts cases whose Red was already raised when the disturbance began (a "
                     "pre-existing trigger, visible again in the uninjected control): gating was then already "
                     "active, so those containments are not detections of the disturbance."))
    rows = []
    arms = [(GATE_FREE, "baseline"), (GATE_FREE, "envelope_only")] + \
        [(cfg, arm) for cfg in ev.extra.get("configs", ("v1", "v2a", "v2b")) for arm in ("intent_only", "full")]
    for cfg, arm in arms:
        s = fi_summary(ev.cases, cfg, arm)
        rows.append([cfg, arm, f"{s['exits']}/{s['cases']}", _f(s["gate_detection_rate"], pct=True),
                     s["red_at_t0"], f"{s['gate_before_exit']}/{s['baseline_exits']}",
                     _f(s["median_lead_to_exit_ms"], 0),
                     f"{s['before_onset']}/{s['with_onset']}", _f(s["median_lead_to_onset_ms"], 0),
                     _f(s["median_env_after_t0_ms"], 0), _f(s["containment_rate"], pct=True), _f(s["median_red_ms"], 0),
                     _f(s["median_red_clear_ms"], 0), s["red_never_cleared"],
                     _f(s["uninjected_false_trigger_rate"], pct=True) if s["controls"] else "–"])
    B.append(("table", ["cfg", "arm", "exits", "gate", "Red at t0", "gate before exit", "median lead to exit ms",
                        "gate before onset", "median lead to onset ms", "env after t0 ms", "contained",
                        "Red ms", "Red clear ms", "Red never cleared", "control Red"], rows))
    rows = []
    for cfg, (n_clean, s) in clean_summaries(ev.cases, ev.extra.get("configs", ("v1", "v2a", "v2b"))).items():
        rows.append([cfg, f"{n_clean}/{len(ev.cases)}", f"{s['baseline_exits']}/{n_clean}",
                     _f(s["gate_detection_rate"], pct=True), f"{s['gate_before_exit']}/{s['baseline_exits']}",
                     _f(s["median_lead_to_exit_ms"], 0), f"{s['before_onset']}/{s['with_onset']}",
                     _f(s["containment_rate"], pct=True), _f(s["median_red_clear_ms"], 0)])
    B += [("h3", "Detections attributable to the disturbance (Full arm, clean cases)"),
          ("p", "A clean case is one whose uninjected control never goes Red under that configuration and whose "
                "injected run is not Red at t0: there every Red is a response to the disturbance, so these rows "
                "measure detection without the pre-existing triggers counted above."),
          ("table", ["cfg", "clean cases", "Baseline exits", "gate", "gate before exit", "median lead to exit ms",
                     "gate before onset", "contained", "Red clear ms"], rows)]
    rows = []
    for src in sorted(fi["by_source"]):
        cs = [x for x in ev.cases if x.source == src]
        s = fi_summary(cs, PRIMARY_CONFIG, "full")
        b = fi_summary(cs, GATE_FREE, "baseline")
        rows.append([src, len(cs), f"{b['exits']}/{len(cs)}", _f(s["gate_detection_rate"], pct=True),
                     _f(s["gate_before_exit_rate"], pct=True), _f(s["median_lead_to_exit_ms"], 0),
                     _f(s["containment_rate"], pct=True), _f(s["median_red_clear_ms"], 0),
                     _f(s["uninjected_false_trigger_rate"], pct=True),
                     dict(Counter(x.kind for x in cs))])
    B += [("h3", f"By source dataset ({PRIMARY_CONFIG}, Full)"),
          ("table", ["source", "cases", "Baseline exits", "gate", "gate before exit", "median lead to exit ms",
                     "contained", "Red clear ms", "control Red", "kinds"], rows)]
    reasons = Counter(s.reason.split(" (")[0].split(":")[0] for s in ev.skipped)
    B += [("h3", "Skipped interactions"), ("table", ["reason", "count"], [[k, v] for k, v in reasons.most_common()]),
          ("p", "The full list with every reason is in `skipped.csv`.")]
    B.append(("img", _fig_hist({cfg: fi_summary(ev.cases, cfg, "full")["leads_exit_ms"]
                                for cfg in ev.extra.get("configs", ("v1", "v2a", "v2b"))},
                               "gate lead to the Baseline's corridor exit (ms)",
                               "fault injection: lead-time to corridor exit (Full)", figdir / "lead_exit.png"),
              "Lead time of the gate to the Baseline's corridor exit"))
    s = fi_summary(ev.cases, PRIMARY_CONFIG, "full")
    B.append(("img", _fig_hist({"Red duration after t0": s["red_ms"], "Red clear after disturbance": s["red_clear"]},
                               "ms", f"fault injection ({PRIMARY_CONFIG}, Full): Red duration and time to clear",
                               figdir / "red_duration.png"), "Red duration (the cost of gating)"))
    # false triggers
    B.append(("h2", "False triggers on nominal segments (paper Table III)"))
    ft0 = c["false_triggers"]
    mins = ft0[0]["minutes"] if ft0 else 0.0
    n_sc = sum(1 for n in ev.nominal if n.counts and n.counts[0].cycles)
    B.append(("p", f"{mins:.2f} min of nominal cycles ({n_sc} scenes with a nominal segment; paper: "
                   f"{paper.NOMINAL_MINUTES} min at 2 Hz, ours every 100 ms cycle)."))
    rows = []
    for r in ft0:
        base_cfg = r["config"].split("/")[0]
        elig = "pure" if r["config"].endswith("/pure") else "deployed"
        pf = paper.FALSE_TRIGGERS.get(base_cfg) if r["variant"] == "full" and elig == "deployed" else None
        pa = paper.FALSE_TRIGGER_ABLATION.get((r["variant"], elig)) if base_cfg == PRIMARY_CONFIG else None
        ptxt = f"{pf[0]}, {pf[1]}/min, Y {pf[2]}%, R {pf[3]}%" if pf else (f"{pa} triggers" if pa is not None else "–")
        rows.append([r["config"], r["variant"], r["triggers"], f"{r['minutes']:.2f}", f"{r['per_minute']:.3f}",
                     _f(r["yellow_frac"], pct=True), _f(r["red_frac"], pct=True), ptxt])
    B.append(("table", ["config", "variant", "triggers", "minutes", "per min", "Yellow", "Red", "paper"], rows))
    anat = []
    for cfg in ev.extra.get("configs", ("v1", "v2a", "v2b")):
        trig = triggers_of(ev.nominal, cfg, "full", "deployed")
        if not trig:
            anat.append([cfg, 0, "–", "–", "–", "–", "–"])
            continue
        conf = sorted(t.confidence for t in trig)
        labels = Counter(t.label or "none (geometry)" for t in trig).most_common(3)
        modes = Counter(t.pi_pred for t in trig).most_common(2)
        anat.append([cfg, len(trig), sum(t.routed_uncertain for t in trig),
                     ", ".join(f"{k} {v}" for k, v in labels), ", ".join(f"{k} {v}" for k, v in modes),
                     f"{conf[len(conf) // 2]:.2f}", sum(1 for t in trig if 1.0 - t.confidence >= _theta_on(cfg))])
    B.append(("h3", "Trigger anatomy (full, deployed): what drives each false Red"))
    B.append(("table", ["config", "triggers", "routed through `uncertain`", "MAP label (top 3)", "π_pred (top 2)",
                        "median c_t", "1 − c alone ≥ θ_on"], anat))
    B.append(("p", "Every trigger of every configuration and variant, with its scene, time, agent, label, c_t, "
                   "π_pred and s̄, is listed in `triggers.csv`."))
    # anticipation
    B.append(("h2", "Anticipation on tracks (paper Table IV)"))
    a0 = ev.anticipation[0] if ev.anticipation else None
    B.append(("p", f"{a0.positives if a0 else 0} positive and {a0.negatives if a0 else 0} negative tracks "
                   f"({ev.split} split; paper 394 / 1,863). Primary gate ({PRIMARY_CONFIG}) with the variant's score "
                   "and eligibility; θ_on swept; rows at each variant's best Youden J and at one common matched FP "
                   "level: the lower of the best-J FPs of the paper's pair, full (deployed) and geometry-only "
                   "(pure); each variant's matched row is its highest detection at FP ≤ that level. The fused "
                   "row's θ comes from val."))
    rows = []
    for r in ev.anticipation:
        pp = paper.ANTICIPATION.get((r.variant, r.matched_fp)) \
            if paper.ANTICIPATION_ELIGIBILITY.get(r.variant) == r.eligibility else None
        rows.append([r.variant, r.eligibility, "matched FP" if r.matched_fp else "best J", f"{r.theta:.2f}",
                     f"{r.detection:.3f}", f"{r.fp:.3f}", f"{r.j:.3f}", r.anticipated, _f(r.lead_s, 1),
                     "–" if pp is None else f"θ {pp[0]}, det {pp[1]}, FP {pp[2]}, {pp[3]}, {pp[4]} s"])
    B.append(("table", ["variant", "eligibility", "row", "θ", "det", "FP", "J", "anticipated", "lead s", "paper"],
              rows))
    det = {(r.variant, r.eligibility, r.matched_fp): r.detection for r in ev.anticipation}
    g, f_ = det.get(("geometry_only", "pure", True)), det.get(("full", "deployed", True))
    if g is not None and f_ is not None:
        B.append(("p", f"Paper headline (geometry-only beats the model at matched FP, 0.800 vs 0.234): here "
                       f"geometry-only (pure) {g:.3f} vs full (deployed) {f_:.3f} with `{ev.model_id}`: "
                       + ("holds." if g > f_ else "does not hold.")))
    comp = ev.extra.get("compare", {})
    if comp:
        rows = []
        for mid, blob in sorted(comp.items()):
            r = {(x["variant"], x["eligibility"], x["matched_fp"]): x for x in blob["rows"]}
            f, g = r.get(("full", "deployed", True)), r.get(("geometry_only", "pure", True))
            fb, gb = r.get(("full", "deployed", False)), r.get(("geometry_only", "pure", False))
            fu = r.get(("fused", "deployed", False))
            if f is None or g is None:
                continue
            rows.append([mid, f"{f['fp']:.3f} / {g['fp']:.3f}", f"{f['detection']:.3f}", f"{g['detection']:.3f}",
                         "yes" if g["detection"] > f["detection"] else "no",
                         f"{fb['j']:.3f}" if fb else "–", f"{gb['j']:.3f}" if gb else "–",
                         f"{fu['detection']:.3f} / {fu['fp']:.3f}" if fu else "–"])
        B += [("h3", "Does geometry-only beat the model at matched FP? (paper: 0.800 vs 0.234, FP 0.093)"),
              ("table", ["model", "matched FP (full / geometry)", "full det", "geometry-only det", "geometry wins",
                         "full best J", "geometry best J", "fused (deployed) det / FP"], rows)]
    if ev.fused.grid:
        lams = sorted({g[0] for g in ev.fused.grid})
        ws = sorted({g[1] for g in ev.fused.grid})
        jv = {(g[0], g[1]): g[2] for g in ev.fused.grid}
        B += [("h3", "Fused score fit (ours, docs/spec.md §10.3): best Youden J on the train tracks per (λ, w)"),
              ("p", f"s = (1 − c) + λ·d + w·geo under {PRIMARY_CONFIG} (deployed). Chosen λ = {ev.fused.lam}, "
                    f"w = {ev.fused.weight} (train J {ev.fused.train_j:.3f}); θ_on = {ev.fused.theta} from val "
                    f"(J {ev.fused.val_j:.3f})."
                    + (" The fit chose the full score itself (λ = 1, w = 0): on the train tracks neither a "
                       "geometric weight nor another λ separates conflict tracks better, so the fused rows repeat "
                       "the full rows." if ev.fused.is_full else "")
                    + " A flat surface means the geometric cue adds little beyond (1 − c) and d on train."),
              ("table", ["λ \\ w", *[f"{w:g}" for w in ws]],
               [[f"{lam:g}", *[f"{jv[(lam, w)]:.3f}" if (lam, w) in jv else "–" for w in ws]] for lam in lams])]
    B.append(("img", _fig_roc(ev, figdir / "roc.png"), "θ sweep (ROC) per score variant"))
    B.append(("img", _fig_reliability(ev, figdir / "reliability.png"), "Reliability diagram of the intent model"))
    # ablation on the fault-injection corpus
    rows = []
    for v in ev.extra.get("variants", ()):
        for e in ev.extra.get("eligibilities", ()):
            s = fi_summary(ev.cases, PRIMARY_CONFIG, "full", v, e)
            ftr = next((r for r in ft0 if r["config"] == config_label(PRIMARY_CONFIG, e) and r["variant"] == v), None)
            rows.append([v, e, _f(s["gate_detection_rate"], pct=True), _f(s["gate_before_exit_rate"], pct=True),
                         _f(s["median_lead_to_exit_ms"], 0), f"{s['before_onset']}/{s['with_onset']}",
                         _f(s["containment_rate"], pct=True), _f(s["median_red_clear_ms"], 0),
                         _f(s["uninjected_false_trigger_rate"], pct=True) if s["controls"] else "–",
                         "–" if ftr is None else f"{ftr['per_minute']:.3f}"])
    B += [("h2", f"Ablation ({PRIMARY_CONFIG} gate): fault injection and nominal set"),
          ("table", ["variant", "eligibility", "gate", "before exit", "lead to exit ms", "before onset", "contained",
                     "Red clear ms", "control Red", "nominal triggers/min"], rows)]
    # prereg
    B.append(("h2", "Preregistered acceptance (paper Table II)"))
    B.append(("table", ["id", "criterion", "ours", "verdict", "paper"],
              [[v["id"], v["criterion"], v["value"], v["verdict"], paper.PREREG.get(v["id"], "–")]
               for v in c["prereg"]]))
    B += _speed(ev)
    B += _case_figs(ev, figdir)
    if ev.item_errors:
        B += [("h3", "Unreadable data files"), ("table", ["file", "reason"], [list(x) for x in ev.item_errors])]
    return B


def md_cell(x: object) -> str:
    """One markdown table cell: ``|`` shown as ``/`` and line breaks as a visible ``\\n`` (a scene id
    holding a newline would otherwise end the table row).

    >>> md_cell("scene|a\\nb")
    'scene/a\\\\nb'
    """
    return str(x).replace("|", "/").replace("\r", "\\r").replace("\n", "\\n")


def render_md(blocks: Sequence[Block], root: Path) -> str:
    out = []
    for b in blocks:
        kind = b[0]
        if kind in ("h1", "h2", "h3"):
            out.append("#" * int(kind[1]) + " " + b[1] + "\n")
        elif kind == "p":
            out.append(b[1] + "\n")
        elif kind == "table":
            head, rows = b[1], b[2]
            out.append("| " + " | ".join(map(str, head)) + " |")
            out.append("|" + "---|" * len(head))
            out += ["| " + " | ".join(md_cell(x) for x in r) + " |" for r in rows]
            out.append("")
        elif kind == "img":
            out.append(f"![{b[2]}]({Path(b[1]).relative_to(root).as_posix()})\n")
    return "\n".join(out) + "\n"


def render_html(blocks: Sequence[Block]) -> str:
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>intentgate report</title><style>"
           "body{font-family:sans-serif;max-width:1200px;margin:auto;font-size:14px}"
           "table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:2px 6px;font-size:12px}"
           "th{background:#eee}img{max-width:100%}</style></head><body>"]
    for b in blocks:
        kind = b[0]
        if kind in ("h1", "h2", "h3"):
            out.append(f"<{kind}>{html.escape(b[1])}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{html.escape(b[1])}</p>")
        elif kind == "table":
            out.append("<table><tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in b[1]) + "</tr>")
            out += ["<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in r) + "</tr>" for r in b[2]]
            out.append("</table>")
        elif kind == "img":
            data = base64.b64encode(Path(b[1]).read_bytes()).decode()
            out.append(f"<figure><img src='data:image/png;base64,{data}' alt='{html.escape(b[2])}'>"
                       f"<figcaption>{html.escape(b[2])}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


def write_report(ev: Evaluation, out: Path) -> dict[str, Path]:
    """index.md, index.html, skipped.csv, triggers.csv and results.json under ``out``."""
    from ..replay.harness import write_json_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    blocks = build_blocks(ev, out / "fig")
    (out / "index.md").write_text(render_md(blocks, out))
    (out / "index.html").write_text(render_html(blocks))
    with open(out / "skipped.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["source", "scene_id", "agent_id", "kind", "t0", "reason"])
        for s in ev.skipped:
            w.writerow([s.source, s.scene_id, s.agent_id, s.kind, s.t0, s.reason])
    with open(out / "triggers.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["config", "variant", "eligibility", "scene_id", "t", "agent_id", "label", "confidence",
                    "pi_pred", "s_bar", "uncertain_before", "routed_uncertain"])
        for sc in ev.nominal:
            for cnt in sc.counts:
                for t in cnt.anatomy:
                    w.writerow([cnt.config, cnt.variant, cnt.eligibility, t.scene_id, t.t, t.agent_id, t.label,
                                t.confidence, t.pi_pred, t.s_bar, t.uncertain_before, t.routed_uncertain])
    clean = {cfg: {k: summ[k] for k in ("baseline_exits", "gate_detection_rate", "gate_before_exit_rate",
                                        "median_lead_to_exit_ms", "containment_rate")} | {"cases": n}
             for cfg, (n, summ) in clean_summaries(ev.cases, ev.extra.get("configs", ("v1", "v2a", "v2b"))).items()}
    write_json_atomic(out / "results.json", {**ev.contract(), "fused": asdict(ev.fused), "timings": ev.timings,
                                             "clean_cases": clean, "cache": ev.cache,
                                             "cases": [c.to_json() for c in ev.cases]})
    return {"md": out / "index.md", "html": out / "index.html"}
