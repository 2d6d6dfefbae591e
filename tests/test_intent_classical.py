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
from intentgate.intent.splits import load_split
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


def test_gbm_is_registered_and_conforms(tmp_path, corpus) -> None:
    """``gbm``: the IntentModel contract (shape, finite logits, tau > 0, model_id), fitted or loaded."""
    from intentgate.intent import IntentModel

    m = create_model("gbm", corpus=corpus)
    assert isinstance(m, IntentModel) and m.model_id.startswith("classical-hgb+gbm@") and m.tau > 0
    val = load_split(corpus, "val")
    z = m.logits(val.records)
    assert z.shape == (len(val.records), 5) and np.all(np.isfinite(z)) and m.logits([]).shape == (0, 5)
    majority = np.bincount(val.labels, minlength=5).max() / len(val.labels)
    assert evaluate_logits(z, val.labels, m.tau).accuracy > majority + 0.05
    m.save(tmp_path / "g")
    np.testing.assert_allclose(create_model("gbm", path=tmp_path / "g").logits(val.records[:5]), z[:5])
    ClassicalIntentModel.fit(val.records, val.labels).save(tmp_path / "lr")
    with pytest.raises(ValueError, match="not gradient boosting"):
        create_model("gbm", path=tmp_path / "lr")


def test_blend_is_registered_conforms_and_is_the_mean_of_its_members_log_probabilities(corpus) -> None:
    """``gbm+logreg``: the IntentModel contract; its logits are the mean of gbm's and logistic
    regression's log-probabilities fitted on the same train split; τ is fitted on val; members that read
    different record columns are refused."""
    from intentgate.intent import IntentModel
    from intentgate.intent.calibration import fit_temperature
    from intentgate.intent.classical import GBM_CONFIG, BlendIntentModel, log_softmax

    assert "gbm+logreg" in model_names()
    m = create_model("gbm+logreg", corpus=corpus)
    assert isinstance(m, IntentModel) and m.model_id.startswith("blend(classical-hgb+fit@") and m.tau > 0
    val = load_split(corpus, "val")
    z = m.logits(val.records)
    assert z.shape == (len(val.records), 5) and np.all(np.isfinite(z)) and m.logits([]).shape == (0, 5)
    np.testing.assert_allclose(np.exp(z).sum(axis=1) <= 1.0 + 1e-9, True)  # a geometric mean sums to <= 1
    recs, labels = _train(corpus)
    g, lr = ClassicalIntentModel.fit(recs, labels, GBM_CONFIG), ClassicalIntentModel.fit(recs, labels)
    np.testing.assert_allclose(z, (log_softmax(g.logits(val.records)) + log_softmax(lr.logits(val.records))) / 2,
                               atol=1e-9)
    assert m.tau == pytest.approx(fit_temperature(z, val.labels).tau)
    majority = np.bincount(val.labels, minlength=5).max() / len(val.labels)
    assert evaluate_logits(z, val.labels, m.tau).accuracy > majority + 0.05
    with pytest.raises(ValueError, match="same record column"):
        BlendIntentModel([g, ClassicalIntentModel.fit(recs, labels, ClassicalConfig(record_column="record_v3"))])
    with pytest.raises(ValueError, match="corpus"):
        create_model("gbm+logreg")


def test_eval_prints_several_models_side_by_side(tmp_path, corpus, capsys) -> None:
    import json

    ClassicalIntentModel.fit(*_train(corpus)).save(tmp_path / "lr")
    out = tmp_path / "eval.json"
    assert main(["intent", "eval", "--corpus", str(corpus), "--model", "gbm", "--model", "classical",
                 "--classical", str(tmp_path / "lr"), "--model", "heuristic", "--json", str(out)]) == 0
    cap = capsys.readouterr()
    table = cap.out.splitlines()
    assert table[0].split()[:8] == ["model", "n", "acc", "NLL", "ECE", "floor", "xfit", "tau"]
    assert [ln.split()[0] for ln in table[2:5]] == ["gbm", "classical", "heuristic"] and "paper" in table[5]
    assert "accuracy" in cap.err and "NLL" in cap.err and "ECE" in cap.err
    blob = json.loads(out.read_text())
    assert set(blob["models"]) == {"gbm", "classical", "heuristic"}
    for v in blob["models"].values():
        assert {"model", "n", "accuracy", "ece", "nll", "tau", "per_label", "confusion", "ece_floor",
                "ece_floor_p95", "ece_crossfit", "crossfit_groups"} <= set(v)
        assert 0.0 <= v["ece_floor"] <= v["ece_floor_p95"] <= 1.0
        assert v["crossfit_groups"] < 2 or 0.0 <= v["ece_crossfit"] <= 1.0
        assert v["scenes"] == v["crossfit_groups"] >= 1 and 0 < v["largest_share"] <= 1
        assert v["largest_windows"] == round(v["largest_share"] * v["n"])
    assert f"holds {v['largest_windows']} (" in cap.err and v["largest_scene"] in cap.err
    # the first model against each other one, on the same windows
    assert set(blob["paired"]) == {"gbm-classical", "gbm-heuristic"}
    for name in ("classical", "heuristic"):
        p = blob["paired"][f"gbm-{name}"]
        want = blob["models"]["gbm"]["accuracy"] - blob["models"][name]["accuracy"]
        assert p["diff"] == pytest.approx(want) and p["ci95"][0] <= p["diff"] <= p["ci95"][1]
    assert "gbm − heuristic: accuracy" in cap.out


def test_v5_features_carry_the_rates_and_a_model_reads_one_layout_family(tmp_path) -> None:
    from intentgate.intent.classical import FEATURE_NAMES_V5, cheap_spec, feature_names

    rec5 = "150 -31 33 -125 | 210 -34 140 15 noise 12 -4 right 0 pre passes"
    f = dict(zip(FEATURE_NAMES_V5, features([rec5])[0], strict=True))
    assert f["ego_accel"] == pytest.approx(-3.1) and f["closing_rate"] == pytest.approx(1.2)
    assert f["speed_rate"] == 0 and f["speed_rate_noise"] == 1 and f["ego_accel_noise"] == 0
    rec4 = "150 33 -125 | 210 -34 140 15 -4 right 0 pre passes"
    np.testing.assert_array_equal(features([rec5])[0, :len(FEATURE_NAMES)], features([rec4])[0])
    with pytest.raises(ValueError, match="mix v5"):
        features([rec5, rec4])
    assert feature_names("record_v5") == FEATURE_NAMES_V5 and feature_names("record_v2") == FEATURE_NAMES
    assert cheap_spec("gbm@record_v5") == ("gbm", "record_v5")
    for bad in ("gbm@record_v9", "lm@record_v5", "gbm+x"):
        with pytest.raises(ValueError, match="expected one of"):
            cheap_spec(bad)
    corpus = make_corpus(tmp_path / "c5", n_scenes=40, rates=True)
    tr, val = load_split(corpus, "train", "record_v5"), load_split(corpus, "val", "record_v5")
    m = ClassicalIntentModel.fit(tr.records, tr.labels, ClassicalConfig(record_column="record_v5"))
    m.save(tmp_path / "m5")
    back = ClassicalIntentModel.load(tmp_path / "m5")
    np.testing.assert_allclose(back.logits(val.records), m.logits(val.records))
    with pytest.raises(ValueError, match="fitted on record_v5"):
        m.logits(load_split(corpus, "val", "record_v4").records)


def test_cv_and_eval_of_a_cheap_model_on_v5_records_pair_it_with_its_default(tmp_path, capsys) -> None:
    """On a corpus whose yield depends on a braking rate, gbm@record_v5 beats gbm (which reads v1 records,
    without rates) under scene CV, and `intent cv` prints and stores the pair."""
    import json

    corpus = make_corpus(tmp_path / "c5", n_scenes=60, rates=True)
    out = tmp_path / "cv.json"
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "gbm", "--model", "gbm@record_v5",
                 "--model", "gbm+logreg@record_v5", "--folds", "3", "--json", str(out)]) == 0
    cap = capsys.readouterr().out
    blob = json.loads(out.read_text())
    p = blob["paired"]["gbm@record_v5-gbm"]
    assert p["diff"] > 0.05 and p["ci95"][0] > 0, p
    assert "gbm@record_v5 − gbm: accuracy +" in cap and "gbm+logreg@record_v5: grouped-by-scene" in cap
    assert set(blob["paired"]) == {"gbm@record_v5-gbm"}  # gbm+logreg itself was not run: no pair
    with pytest.raises(SystemExit):
        main(["intent", "cv", "--corpus", str(corpus), "--model", "gbm@record_v7"])
    ev = tmp_path / "ev.json"
    assert main(["intent", "eval", "--corpus", str(corpus), "--model", "gbm+logreg@record_v5", "--model", "gbm+logreg",
                 "--json", str(ev)]) == 0
    e = json.loads(ev.read_text())
    assert e["paired"]["gbm+logreg@record_v5-gbm+logreg"]["diff"] > 0
    table = capsys.readouterr().out.splitlines()[:4]  # header, rule, two rows: the long name widens its column
    assert table[2].startswith("gbm+logreg@record_v5 ") and len({len(line) for line in table}) == 1


def _train(corpus):
    tr = load_split(corpus, "train")
    return tr.records, tr.labels


def test_gbm_runs_on_one_openmp_thread_after_torch_set_its_threads(corpus, monkeypatch) -> None:
    """torch.set_num_threads raises the OpenMP thread count that sklearn then uses; gbm pins it to 1."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from sklearn.ensemble import HistGradientBoostingClassifier

    torch = pytest.importorskip("torch")
    torch.set_num_threads(2)
    seen: list[int] = []
    real_fit, real_proba = HistGradientBoostingClassifier.fit, HistGradientBoostingClassifier.predict_proba

    def spy(real):
        def f(self, *a, **k):
            seen.extend(i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "openmp")
            return real(self, *a, **k)
        return f

    monkeypatch.setattr(HistGradientBoostingClassifier, "fit", spy(real_fit))
    monkeypatch.setattr(HistGradientBoostingClassifier, "predict_proba", spy(real_proba))
    recs, labels = _train(corpus)
    m = ClassicalIntentModel.fit(recs, labels, ClassicalConfig(kind="hgb"))
    m.logits(recs[:4])
    if not seen:
        pytest.skip("no OpenMP runtime loaded by scikit-learn here")
    assert set(seen) == {1}
