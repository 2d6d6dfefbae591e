"""Classical comparison model: the record's numeric descriptor vector → intent logits.

Reads exactly what the language model reads (the serialized record, via `parse_record`), turns it into a
fixed numeric vector (`features`), and fits multinomial logistic regression (``kind="logreg"``, default;
stored as JSON, inference in numpy) or gradient boosting (``kind="hgb"``, stored as a pickle next to the
JSON; needs scikit-learn at inference). Logits are log-probabilities, so `tau` applies as for the LM.
Registered as ``classical`` (the shipped logistic regression) and ``gbm`` (gradient boosting: a saved
model, or one fitted on a corpus's train split when created with ``corpus=``).

>>> rec = ("ego speed=+20.0m/s offset=+0.00m lat_rate=+0.00m/s | agent lon=+25.0m lat=+0.1m "
...        "closing=+0.2m/s heading=+0deg lane=ego occluded=0 phase=pre | pi_pred=closes_gap")
>>> features([rec]).shape == (1, len(FEATURE_NAMES))
True

v5 records (`intentgate.serialize`, the past-acceleration rates) give `FEATURE_NAMES_V5`: the same vector plus
each rate (0 where ``noise``) and its ``noise`` indicator. A model reads one layout family: v5 records, or
records without rates; a fitted model refuses the other (`ClassicalIntentModel.logits`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Hashable
from ..serialize import parse_record
from ..types import LABELS, LANES, MODES, PHASES
from .calibration import check_tau, evaluate_logits, fit_temperature
from .lmconfig import RECORD_COLUMNS
from .protocol import register_model
from .splits import corpus_hash, load_split

_NUM = ("ego_speed", "ego_offset", "ego_lat_rate", "lon", "lat", "closing", "heading_sin", "heading_cos",
        "abs_lat", "ttc_inv", "lon_noise", "lat_noise", "closing_noise", "occluded")
FEATURE_NAMES: tuple[str, ...] = _NUM + tuple(f"lane={v}" for v in LANES) + \
    tuple(f"phase={v}" for v in PHASES) + tuple(f"pi_pred={v}" for v in MODES)
#: The v5 rates' columns: each rate in m/s² (0 where ``noise``) and its ``noise`` indicator.
RATE_FEATURES: tuple[str, ...] = ("ego_accel", "speed_rate", "closing_rate", "ego_accel_noise", "speed_rate_noise",
                                  "closing_rate_noise")
FEATURE_NAMES_V5: tuple[str, ...] = FEATURE_NAMES + RATE_FEATURES


def feature_names(record_column: str) -> tuple[str, ...]:
    """The feature vector of a model that reads ``record_column``: `FEATURE_NAMES_V5` for ``record_v5``."""
    return FEATURE_NAMES_V5 if record_column == "record_v5" else FEATURE_NAMES
#: File names inside a classical model directory.
MODEL_JSON = "classical.json"
MODEL_PICKLE = "classical_hgb.pkl"


def _one_openmp_thread() -> Any:
    """Run gradient boosting on one OpenMP thread: a few thousand windows fit in seconds that way.

    Once torch has set its thread count (any process that loaded the LM), sklearn's OpenMP loops run
    on that many threads whatever ``OMP_NUM_THREADS`` says; beside a busy core (a training in the
    background) their spin-waits turned a 6 s fit into more than 13 minutes here.
    """
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="openmp")


def features(records: Sequence[str]) -> np.ndarray:
    """(n, len(FEATURE_NAMES)) float64 descriptor vectors, (n, len(FEATURE_NAMES_V5)) for v5 records;
    ``noise`` fields → 0 plus an indicator. v5 records mixed with others raise `ValueError`."""
    parsed = [parse_record(rec) for rec in records]
    v5 = {r.layout == 5 for r in parsed}
    if len(v5) > 1:
        raise ValueError("records mix v5 (with past-acceleration rates) and older layouts: one feature set each")
    names = FEATURE_NAMES_V5 if v5 == {True} else FEATURE_NAMES
    out = np.zeros((len(records), len(names)), dtype=np.float64)
    col = {n: i for i, n in enumerate(names)}
    for i, r in enumerate(parsed):
        row = out[i]
        if r.layout == 5:
            for name, v in (("ego_accel", r.ego_accel), ("speed_rate", r.speed_rate),
                            ("closing_rate", r.closing_rate)):
                if v is None:
                    row[col[f"{name}_noise"]] = 1.0
                else:
                    row[col[name]] = v
        row[col["ego_speed"]] = r.ego_speed
        row[col["ego_offset"]] = r.ego_offset
        row[col["ego_lat_rate"]] = r.ego_lat_rate
        for name, v in (("lon", r.lon), ("lat", r.lat), ("closing", r.closing)):
            if v is None:
                row[col[f"{name}_noise"]] = 1.0
            else:
                row[col[name]] = v
        h = np.deg2rad(r.heading)
        row[col["heading_sin"]], row[col["heading_cos"]] = np.sin(h), np.cos(h)
        row[col["abs_lat"]] = abs(r.lat) if r.lat is not None else 0.0
        if r.lon is not None and r.closing is not None:
            row[col["ttc_inv"]] = float(np.clip(r.closing / max(abs(r.lon), 1.0), -5.0, 5.0))
        row[col["occluded"]] = float(r.occluded)
        row[col[f"lane={r.lane}"]] = 1.0
        row[col[f"phase={r.phase}"]] = 1.0
        row[col[f"pi_pred={r.pi_pred}"]] = 1.0
    return out


@dataclass(frozen=True, slots=True)
class ClassicalConfig(Hashable):
    """Which classical model, and its fit settings."""

    kind: str = "logreg"  # "logreg" (multinomial logistic regression) or "hgb" (gradient boosting)
    c: float = 1.0  # logreg inverse L2 strength
    class_weight: str = "none"  # "none" or "balanced"
    max_iter: int = 2000  # logreg / hgb iterations
    hgb_learning_rate: float = 0.1  # hgb shrinkage
    hgb_max_leaf_nodes: int = 31  # hgb tree size
    record_column: str = "record_v1"  # corpus column
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("logreg", "hgb"):
            raise ValueError(f"kind must be 'logreg' or 'hgb', got {self.kind!r}")
        if self.class_weight not in ("none", "balanced"):
            raise ValueError(f"class_weight must be 'none' or 'balanced', got {self.class_weight!r}")


class ClassicalIntentModel:
    """`IntentModel` over `features`; logits are log class probabilities (LABELS order)."""

    def __init__(self, config: ClassicalConfig, mean: np.ndarray, scale: np.ndarray,
                 coef: np.ndarray | None = None, intercept: np.ndarray | None = None, estimator: Any = None,
                 tau: float = 1.0, name: str = "fit") -> None:
        self.config = config
        self.mean, self.scale = mean, scale  # (d,) standardisation
        self.coef, self.intercept = coef, intercept  # (5, d), (5,) for logreg
        self.estimator = estimator  # fitted sklearn estimator for hgb
        self.tau = float(tau)
        self.name = name
        self.source: Path | None = None  # directory it was loaded from (None: fitted in memory)
        self.model_id = f"classical-{config.kind}+{name}@{config.content_hash()}"

    @staticmethod
    def fit(records: Sequence[str], labels: np.ndarray, config: ClassicalConfig | None = None) -> ClassicalIntentModel:
        """Fit on records (n,) and int labels (n,) in LABELS order."""
        config = config or ClassicalConfig()
        x = features(records)
        y = np.asarray(labels, dtype=np.int64)
        mean = x.mean(axis=0)
        scale = x.std(axis=0)
        scale[scale < 1e-9] = 1.0
        xs = (x - mean) / scale
        cw = None if config.class_weight == "none" else "balanced"
        if config.kind == "logreg":
            from sklearn.linear_model import LogisticRegression

            est = LogisticRegression(C=config.c, max_iter=config.max_iter, class_weight=cw,
                                     random_state=config.seed)
            est.fit(xs, y)
            coef = np.zeros((len(LABELS), x.shape[1]))
            icpt = np.full(len(LABELS), -30.0)  # classes absent from the fit set: ~zero probability
            if len(est.classes_) == 2:  # sklearn stores one row for binary problems
                coef[est.classes_[1]], icpt[est.classes_[1]] = est.coef_[0], est.intercept_[0]
                coef[est.classes_[0]], icpt[est.classes_[0]] = 0.0, 0.0
            else:
                coef[est.classes_] = est.coef_
                icpt[est.classes_] = est.intercept_
            return ClassicalIntentModel(config, mean, scale, coef, icpt)
        from sklearn.ensemble import HistGradientBoostingClassifier

        est = HistGradientBoostingClassifier(learning_rate=config.hgb_learning_rate, max_iter=config.max_iter // 10,
                                             max_leaf_nodes=config.hgb_max_leaf_nodes, class_weight=cw,
                                             random_state=config.seed)
        with _one_openmp_thread():
            est.fit(xs, y)
        return ClassicalIntentModel(config, mean, scale, estimator=est)

    def logits(self, records: Sequence[str]) -> np.ndarray:
        """(n, 5) float64 logits (log-probabilities up to a per-row constant)."""
        if len(records) == 0:
            return np.zeros((0, len(LABELS)))
        x = features(records)
        if x.shape[1] != len(self.mean):
            raise ValueError(f"{self.model_id} was fitted on {self.config.record_column} ({len(self.mean)} features); "
                             f"these records give {x.shape[1]} (a v5 record carries rates, older ones do not)")
        xs = (x - self.mean) / self.scale
        if self.coef is not None:
            return xs @ self.coef.T + self.intercept
        p = np.full((len(records), len(LABELS)), 1e-12)
        with _one_openmp_thread():
            p[:, self.estimator.classes_] = np.maximum(self.estimator.predict_proba(xs), 1e-12)
        return np.log(p)

    def save(self, path: str | os.PathLike[str], metrics: dict[str, Any] | None = None) -> Path:
        """Write ``classical.json`` (+ ``classical_hgb.pkl`` for hgb) into directory ``path``."""
        d = Path(path)
        d.mkdir(parents=True, exist_ok=True)
        blob = {"config": asdict(self.config), "config_hash": self.config.content_hash(),
                "features": list(feature_names(self.config.record_column)), "labels": list(LABELS), "tau": self.tau,
                "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "coef": None if self.coef is None else self.coef.tolist(),
                "intercept": None if self.intercept is None else self.intercept.tolist(),
                "metrics": metrics or {}}
        if self.estimator is not None:
            with (d / MODEL_PICKLE).open("wb") as fh:
                pickle.dump(self.estimator, fh)
        (d / MODEL_JSON).write_text(json.dumps(blob, indent=1))
        return d

    @staticmethod
    def load(path: str | os.PathLike[str]) -> ClassicalIntentModel:
        """Read a directory written by `save`; a feature-set or label mismatch raises `ValueError`."""
        d = Path(path)
        f = d / MODEL_JSON
        if not f.is_file():
            raise FileNotFoundError(f"classical model {str(path)!r}: no {MODEL_JSON}")
        refit = "refit it (intentgate intent classical)"
        try:
            blob = json.loads(f.read_text())
        except (json.JSONDecodeError, RecursionError) as exc:
            raise ValueError(f"classical model {f} is corrupt ({type(exc).__name__}); {refit}") from None
        if not isinstance(blob, dict):
            raise ValueError(f"classical model {f} is not a JSON object ({type(blob).__name__}); {refit}")
        try:
            cfg = ClassicalConfig(**blob["config"])
            feats, labels = tuple(blob["features"]), tuple(blob["labels"])
            coef = None if blob["coef"] is None else np.asarray(blob["coef"], float)
            icpt = None if blob["intercept"] is None else np.asarray(blob["intercept"], float)
            mean, scale = np.asarray(blob["mean"], float), np.asarray(blob["scale"], float)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"classical model {f}: malformed ({type(exc).__name__}: {exc}); {refit}") from None
        if feats != feature_names(cfg.record_column) or labels != LABELS:
            raise ValueError(f"classical model {f} was fitted on another feature set or label order")
        if cfg.content_hash() != blob.get("config_hash"):
            raise ValueError(f"classical model {f}: config hash mismatch (edited or corrupt); {refit}")
        n_f, n_l = len(feats), len(LABELS)
        if mean.shape != (n_f,) or scale.shape != (n_f,):
            raise ValueError(f"classical model {f}: mean / scale must be ({n_f},); {refit}")
        if (cfg.kind == "hgb") != (coef is None and icpt is None):  # exactly the model the JSON names
            raise ValueError(f"classical model {f} names kind {cfg.kind!r} but carries "
                             f"{'coefficients' if coef is not None else 'no coefficients'}; {refit}")
        if coef is not None and (coef.shape != (n_l, n_f) or icpt is None or icpt.shape != (n_l,)):
            raise ValueError(f"classical model {f}: coef must be ({n_l}, {n_f}) and intercept ({n_l},); {refit}")
        tau = check_tau(blob.get("tau", 1.0), f"classical model {f}")
        est = None
        if cfg.kind == "hgb":
            with (d / MODEL_PICKLE).open("rb") as fh:  # our own artefact; never load untrusted pickles
                est = pickle.load(fh)
        m = ClassicalIntentModel(cfg, mean, scale, coef, icpt, est, tau=tau, name=d.resolve().name)
        m.source = d
        return m

    @property
    def record_column(self) -> str:
        """Corpus column (serializer version) the model reads."""
        return self.config.record_column


def default_classical_path() -> Path | None:
    """The shipped classical model (``intentgate/adapters/classical``), or None if absent."""
    p = Path(__file__).resolve().parent.parent / "adapters" / "classical"
    return p if (p / MODEL_JSON).is_file() else None


def _factory(adapter: str | os.PathLike[str] | None = None, path: str | os.PathLike[str] | None = None
             ) -> ClassicalIntentModel:
    """``adapter`` (the CLI's name) or ``path``: a directory written by `save`; default: the shipped model."""
    path = adapter if adapter is not None else path
    path = path if path is not None else default_classical_path()
    if path is None:
        raise FileNotFoundError("no classical model shipped; fit one with `intentgate intent classical`")
    return ClassicalIntentModel.load(path)


def fit_on_corpus(corpus: str | os.PathLike[str], config: ClassicalConfig,
                  name: str = "fit") -> tuple[ClassicalIntentModel, dict[str, Any]]:
    """Fit on the corpus train split, τ on its val split; returns ``(model, val metrics)``.

    A degenerate τ (on its bound) raises `DegenerateFitError`; the metrics carry accuracy, NLL and ECE.
    """
    tr = load_split(corpus, "train", config.record_column)
    val = load_split(corpus, "val", config.record_column)
    if len(tr.records) == 0 or len(val.records) == 0:
        raise ValueError(f"corpus {corpus}: the train or val split is empty")
    t0 = time.perf_counter()
    m = ClassicalIntentModel.fit(tr.records, tr.labels, config)
    fit_s = time.perf_counter() - t0
    zv = m.logits(val.records)
    fit = fit_temperature(zv, val.labels)
    m.tau = fit.tau
    m.name = name
    m.model_id = f"classical-{config.kind}+{name}@{config.content_hash()}"
    metrics = evaluate_logits(zv, val.labels, fit.tau).to_dict() | {
        "split": "val", "nll_at_tau1": fit.nll_at_1, "fit_s": round(fit_s, 2),
        "corpus_hash": corpus_hash(corpus), "train_windows": len(tr.records)}
    return m, metrics


#: The gradient-boosting comparison model (``--model gbm``): HistGradientBoosting on the same features.
GBM_CONFIG = ClassicalConfig(kind="hgb")


def default_gbm_path() -> Path | None:
    """A shipped gradient-boosting model (``intentgate/adapters/gbm``), or None (none is shipped)."""
    p = Path(__file__).resolve().parent.parent / "adapters" / "gbm"
    return p if (p / MODEL_JSON).is_file() else None


#: The cheap models a ``NAME@COLUMN`` spec may name (`cheap_spec`).
CHEAP_MODELS: tuple[str, ...] = ("gbm", "classical", "gbm+logreg")


def cheap_spec(spec: str) -> tuple[str, str | None]:
    """A cheap model's CLI name and the record column it reads: ``gbm`` → ``("gbm", None)`` (its default
    column), ``gbm@record_v5`` → ``("gbm", "record_v5")`` (e.g. the v5 records, with the rates).

    >>> cheap_spec("gbm+logreg@record_v5"), cheap_spec("classical")
    (('gbm+logreg', 'record_v5'), ('classical', None))
    """
    name, at, col = spec.partition("@")
    if name not in CHEAP_MODELS or (at and col not in RECORD_COLUMNS):
        raise ValueError(f"{spec!r}: expected one of {CHEAP_MODELS}, optionally @ one of {tuple(RECORD_COLUMNS)}")
    return name, (col if at else None)


def _gbm_factory(path: str | os.PathLike[str] | None = None, corpus: str | os.PathLike[str] | None = None,
                 record_column: str | None = None) -> ClassicalIntentModel:
    """``gbm``: a saved hgb model (``path``), else one fitted now on ``corpus`` (train; τ on val), reading
    ``record_column`` (default: `GBM_CONFIG`'s)."""
    if path is None and corpus is None:
        path = default_gbm_path()
    if path is not None:
        m = ClassicalIntentModel.load(path)
        if m.config.kind != "hgb":
            raise ValueError(f"{path}: a {m.config.kind!r} model, not gradient boosting (hgb)")
        return m
    if corpus is None:
        raise FileNotFoundError("no gradient-boosting model shipped: pass corpus= to fit one, or save one with "
                                "`intentgate intent classical --kind hgb --corpus C --out DIR`")
    cfg = GBM_CONFIG if record_column is None else dataclasses.replace(GBM_CONFIG, record_column=record_column)
    return fit_on_corpus(corpus, cfg, name="gbm")[0]


def log_softmax(z: np.ndarray) -> np.ndarray:
    """Row-wise log-probabilities of logits ``z`` (n, k)."""
    m = z.max(axis=1, keepdims=True)
    return z - m - np.log(np.exp(z - m).sum(axis=1, keepdims=True))


def blend_logits(zs: Sequence[np.ndarray]) -> np.ndarray:
    """The blend of members' logits ``zs`` (each (n, k)): the mean of their log-probabilities, i.e. a
    geometric mean of their probabilities with equal weights. `BlendIntentModel`, the blend's
    cross-validation (`intentgate.training.cv.blend_heldout`) and the ``gbm+logreg`` distillation teacher
    (`intentgate.training.distill.teacher_targets`) all blend this way."""
    return np.mean([log_softmax(z) for z in zs], axis=0)


#: The members of the ``gbm+logreg`` blend, in order (equal weights).
BLEND_CONFIGS: tuple[ClassicalConfig, ...] = (GBM_CONFIG, ClassicalConfig())


class BlendIntentModel:
    """``gbm+logreg``: the geometric mean, with equal weights (not tuned), of the probabilities of
    classical models fitted on the same windows; logits are the mean of the members' log-probabilities
    (each member at τ 1), and `tau` applies to them as for any model. The cheapest strong baseline: on
    the shared corpus it beats each member alone (README), and `intent train --teacher gbm+logreg` is
    distilled from it."""

    def __init__(self, members: Sequence[ClassicalIntentModel], tau: float = 1.0) -> None:
        if len(members) < 2 or len({m.record_column for m in members}) != 1:
            raise ValueError("a blend needs two or more members that read the same record column")
        self.members = list(members)
        self.tau = float(tau)
        self.model_id = "blend(" + "+".join(m.model_id for m in self.members) + ")"

    @staticmethod
    def fit(records: Sequence[str], labels: np.ndarray,
            configs: Sequence[ClassicalConfig] = BLEND_CONFIGS) -> BlendIntentModel:
        return BlendIntentModel([ClassicalIntentModel.fit(records, labels, c) for c in configs])

    def logits(self, records: Sequence[str]) -> np.ndarray:
        if len(records) == 0:
            return np.zeros((0, len(LABELS)))
        return blend_logits([m.logits(records) for m in self.members])

    @property
    def record_column(self) -> str:
        return self.members[0].record_column


def cheap_configs(spec: str) -> tuple[ClassicalConfig, ...]:
    """The configs a cheap model's CLI name (`cheap_spec`) fits: one, or the blend's members, each reading the
    name's record column (default: their own).

    >>> [(c.kind, c.record_column) for c in cheap_configs("gbm+logreg@record_v5")]
    [('hgb', 'record_v5'), ('logreg', 'record_v5')]
    """
    kind, col = cheap_spec(spec)
    if kind == "gbm+logreg":
        return blend_configs(col)
    c = GBM_CONFIG if kind == "gbm" else ClassicalConfig()
    return (c if col is None else dataclasses.replace(c, record_column=col),)


def blend_configs(record_column: str | None = None) -> tuple[ClassicalConfig, ...]:
    """`BLEND_CONFIGS`, each reading ``record_column`` (None: as they are)."""
    if record_column is None:
        return BLEND_CONFIGS
    return tuple(dataclasses.replace(c, record_column=record_column) for c in BLEND_CONFIGS)


def _blend_factory(corpus: str | os.PathLike[str] | None = None,
                   record_column: str | None = None) -> BlendIntentModel:
    """``gbm+logreg``: `BLEND_CONFIGS` fitted now on ``corpus``'s train split, τ on its val split, reading
    ``record_column`` (default: theirs)."""
    if corpus is None:
        raise ValueError("gbm+logreg is fitted on a corpus: pass corpus=")
    configs = blend_configs(record_column)
    col = configs[0].record_column
    tr, val = load_split(corpus, "train", col), load_split(corpus, "val", col)
    if len(tr.records) == 0 or len(val.records) == 0:
        raise ValueError(f"corpus {corpus}: the train or val split is empty")
    m = BlendIntentModel.fit(tr.records, tr.labels, configs)
    m.tau = fit_temperature(m.logits(val.records), val.labels).tau
    return m


register_model("classical", _factory)
register_model("gbm", _gbm_factory)
register_model("gbm+logreg", _blend_factory)
