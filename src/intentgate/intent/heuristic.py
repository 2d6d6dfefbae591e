"""Kinematic intent heuristic: the docs/spec.md §3 labelling rule applied causally, as logits.

The training labels look 2.0 s into the future; this model may only look at the present record
(which encodes the recent past through the interaction phase and the closing speed). Each rule gets a
*margin* (how clearly its condition holds now); margins become the logits of the semantic labels and
a constant is the logit of ``uncertain``. An occluded agent's margins shrink (less evidence), and a
``noise`` field removes the rules that need it. It reads only the serialized text, exactly like the
language model, so the two are interchangeable behind `IntentModel`.

>>> m = KinematicHeuristic()
>>> rec = ("ego speed=+20.0m/s offset=+0.00m lat_rate=+0.00m/s | agent lon=+25.0m lat=+0.1m "
...        "closing=+0.2m/s heading=+0deg lane=ego occluded=0 phase=pre | pi_pred=closes_gap")
>>> from intentgate.types import LABELS
>>> LABELS[int(m.logits([rec]).argmax())]
'block'
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..config import Hashable
from ..serialize import ParsedRecord, parse_record
from ..types import LABELS


@dataclass(frozen=True, slots=True)
class HeuristicConfig(Hashable):
    """Scales of the rule margins (all margins are clipped to ±margin_clip)."""

    uncertain_logit: float = 0.0  # logit of `uncertain`
    margin_clip: float = 5.0  # bound on every margin
    absent: float = -5.0  # margin of a rule whose preconditions fail
    merge_heading_deg: float = 1.0  # deg toward the ego lane where merge evidence starts
    merge_scale_deg: float = 0.5  # deg per unit of merge margin
    pass_ttp_s: float = 2.0  # s, time-to-pass below which an approaching out-of-lane agent is `pass`
    pass_scale_s: float = 0.15  # s per unit of pass margin
    pass_phase_margin: float = 3.0  # margin of `pass` during/after an out-of-lane interaction
    yield_closing: float = -1.0  # m/s, receding faster than this in the ego lane → yield evidence
    yield_scale: float = 1.0  # m/s per unit of yield margin
    block_closing: float = 1.0  # m/s, |closing| below this in the ego lane ahead → block evidence
    block_scale: float = 0.25  # m/s per unit of block margin
    block_range: float = 80.0  # m, block evidence fades linearly to 0 at this range
    occluded_factor: float = 0.6  # margins are multiplied by this for an occluded agent


class KinematicHeuristic:
    """Real, non-LM `IntentModel`: causal kinematic rule → logits."""

    tau: float = 1.0

    def __init__(self, config: HeuristicConfig | None = None, tau: float = 1.0) -> None:
        self.config = config or HeuristicConfig()
        self.tau = tau
        self.model_id = "heuristic-kinematic-v1" if self.config == HeuristicConfig() else \
            f"heuristic-kinematic-v1-{self.config.content_hash()}"

    def _margins(self, r: ParsedRecord) -> list[float]:
        c = self.config
        clip = c.margin_clip
        m = {lab: c.absent for lab in LABELS[:4]}
        out_of_lane = r.lane in ("left", "right", "oncoming")
        if r.lane in ("left", "right") and r.lat is not None:
            toward = -r.heading if r.lat > 0 else r.heading  # deg of heading toward the ego lane
            m["merge"] = (toward - c.merge_heading_deg) / c.merge_scale_deg
        if out_of_lane:
            if r.phase in ("during", "post"):
                m["pass"] = c.pass_phase_margin
            elif r.lon is not None and r.closing is not None and r.closing > 0.1:
                ttp = abs(r.lon) / r.closing
                m["pass"] = (c.pass_ttp_s - ttp) / c.pass_scale_s
        if r.lane == "ego" and r.lon is not None and r.lon > 0 and r.closing is not None:
            m["yield"] = (c.yield_closing - r.closing) / c.yield_scale
            fade = max(0.0, 1.0 - r.lon / c.block_range)
            m["block"] = ((c.block_closing - abs(r.closing)) / c.block_scale) * fade \
                if abs(r.closing) < c.block_closing else c.absent
        vals = [float(np.clip(m[lab], -clip, clip)) for lab in LABELS[:4]]
        if r.occluded:
            vals = [v * c.occluded_factor if v > 0 else v for v in vals]
        return vals + [c.uncertain_logit]

    def logits(self, records: Sequence[str]) -> np.ndarray:
        """(n, 5) logits; a record that does not parse raises `ValueError` naming it."""
        out = np.empty((len(records), len(LABELS)), dtype=np.float64)
        for i, rec in enumerate(records):
            out[i] = self._margins(parse_record(rec))
        return out
