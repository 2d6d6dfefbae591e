"""Classical comparison model: features, fit, save/load, registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sklearn")

from intentgate.checks import check_probabilities
from intentgate.cli import main
from intentgate.intent import create_model, model_names
from intentgate.intent.calibration import evaluate_logits
from intentgate.intent.classical import FEATURE_NAMES, ClassicalConfig, ClassicalIntentModel, features
from intentgate.intent.train import load_split
from test_intent_synth import make_corpus


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    return make_corpus(tmp_path_factory.mktemp("corpus"), n_scenes=60)


def test_features_mark_noise_fields() -> None:
    rec = ("ego speed=+20.0m/s offset=+0.00m lat_rate=+0.00m/s | agent lon=noise lat=+0.1m "
           "closing=noise heading=+90deg lane=left occluded=1 phase=post | pi_pred=crosses_lane")
    f = dict(zip(FEATURE_NAMES, features([rec])[0], strict=True))
    assert f["lon_noise"] == 1 and f["closing_noise"] == 1 and f["lat_noise"] == 0 and f["lon"] == 0
    assert f["lane=left"] == 1 and f["phase=post"] == 1 and f["pi_pred=crosses_lane"] == 1
    assert f["heading_sin"] == pytest.approx(1.0) and f["occluded"] == 1
    with pytest.raises(ValueError):
        features(["not a record"])


@pytest.mark.parametrize("kind", ["logreg", "hgb"])
def test_fit_beats_majority_and_roundtrips(tmp_path, corpus, kind) -> None:
    tr, val = load_split(corpus, "train"), load_split(corpus, "val")
    m = ClassicalIntentModel.fit(tr.records, tr.labels, ClassicalConfig(kind=kind, max_iter=500))
    z = m.logits(val.records)
    acc = evaluate_logits(z, val.labels, 1.0).accuracy
    majority = np.bincount(val.labels, minlength=5).max() / len(val.labels)
    assert acc > majority + 0.05
    m.save(tmp_path / "c")
    back = ClassicalIntentModel.load(tmp_path / "c")
    np.testing.assert_allclose(back.logits(val.records), z)
    assert back.model_id.startswith(f"classical-{kind}")
    assert m.logits([]).shape == (0, 5)


def test_registered_and_loadable_by_name(tmp_path, corpus) -> None:
    assert {"classical", "lm", "heuristic"} <= set(model_names())
    tr = load_split(corpus, "train")
    ClassicalIntentModel.fit(tr.records, tr.labels).save(tmp_path / "c")
    m = create_model("classical", path=tmp_path / "c")
    check_probabilities(m, tr.records[:40])
    assert create_model("classical", adapter=tmp_path / "c").model_id == m.model_id
    (tmp_path / "c" / "classical.json").write_text("{broken")
    with pytest.raises(ValueError, match="corrupt"):
        ClassicalIntentModel.load(tmp_path / "c")


def test_cli_eval_goes_through_the_registry(tmp_path, corpus) -> None:
    """`intent eval --model classical --adapter DIR` loads via `create_model` and reports the same numbers."""
    import json

    tr, val = load_split(corpus, "train"), load_split(corpus, "val")
    m = ClassicalIntentModel.fit(tr.records, tr.labels)
    m.save(tmp_path / "c")
    out = tmp_path / "eval.json"
    assert main(["intent", "eval", "--model", "classical", "--adapter", str(tmp_path / "c"), "--corpus",
                 str(corpus), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    ref = evaluate_logits(m.logits(val.records), val.labels, m.tau)
    assert got["model"] == ClassicalIntentModel.load(tmp_path / "c").model_id and got["adapter"] == str(tmp_path / "c")
    assert got["accuracy"] == pytest.approx(ref.accuracy) and got["split"] == "val"
    assert main(["intent", "eval", "--model", "heuristic", "--adapter", str(tmp_path / "c"), "--corpus",
                 str(corpus)]) != 0  # a model that takes no adapter: a clear error, not a traceback
