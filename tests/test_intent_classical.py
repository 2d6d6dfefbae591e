"""Classical comparison model: features, fit, save/load, registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sklearn")

from intentgate.intent import create_model, model_names  # noqa: E402
from intentgate.intent.calibration import evaluate_logits  # noqa: E402
from intentgate.intent.classical import FEATURE_NAMES, ClassicalConfig, ClassicalIntentModel, features  # noqa: E402
from intentgate.intent.train import load_split  # noqa: E402
from test_intent_synth import make_corpus  # noqa: E402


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
    assert m.logits(tr.records[:2]).shape == (2, 5)
    (tmp_path / "c" / "classical.json").write_text("{broken")
    with pytest.raises(ValueError, match="corrupt"):
        ClassicalIntentModel.load(tmp_path / "c")
