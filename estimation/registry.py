"""Estimators chosen by name (CLI ``--estimator`` and the scenario's ``[estimator] name``).

``ground-truth`` copies the simulation's truth (constant-velocity predictions); the predictors of
:mod:`estimation.predictors` bracket the trackers for planning: ``ground-truth-future`` (true states and true
future paths, the limit) and ``raw-cv`` (raw detections extrapolated at their finite-difference velocity, no
filter). Every other name is the EKF tracker of :mod:`estimation.tracker` with that R estimator for its tracks
(``fixed`` is the paper's conventional KF, ``sdae`` the project's SDAE-tuned EKF, ``sdae-paper`` the paper's
literal eq. 15, ...). ``sdae-imm`` is the SDAE-tuned tracker whose tracks run the interacting multiple model of
:mod:`estimation.imm` (``motion_model="imm"``; any tracker takes that setting too); ``sdae-aq`` the SDAE-tuned
tracker whose tracks adapt their process noise (``adaptive_q="whiteness"``, :mod:`estimation.kalman`), ``sdae-bank``
the same tracker with a bank of filters over q per track instead (``adaptive_q="bank"``, :mod:`estimation.q_bank`;
its predicted paths ``adaptive_q_predictions="nominal-member"``, its update ``robust_update="huber"``, its members
over the noise's colour too, ``q_bank_noise_correlations=(-0.4, 0.0, 0.7)``), the default
(``DEFAULT_ESTIMATOR``).
Factories import their modules on first use, so listing names does not load torch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from estimation import DEFAULT_ESTIMATOR  # noqa: F401  (re-exported: the registry is where users look)
from estimation.factories import FactoryRegistry
from estimation.interfaces import GroundTruthEstimator, ObstacleEstimator

#: R estimators whose tracker needs the SDAE/DAE networks (module ``estimation.sdae_r``)
NETWORK_R_NAMES = ("sdae", "sdae-paper", "sdae-sgd", "dae", "dae-paper")
#: classical R estimators (module ``estimation.r_estimators``)
CLASSICAL_R_NAMES = ("fixed", "oracle", "sage-husa", "innovation", "vb")
#: predictors of module ``estimation.predictors``: name -> class
PREDICTOR_CLASSES = {"ground-truth-future": "GroundTruthFutureEstimator", "raw-cv": "RawCvEstimator"}
#: trackers whose default motion model is the IMM: name -> R estimator name
IMM_TRACKER_NAMES = {"sdae-imm": "sdae"}
#: trackers with adaptive process noise by default: name -> R estimator name
ADAPTIVE_Q_TRACKER_NAMES = {"sdae-aq": "sdae", "sdae-bank": "sdae"}
#: their ``adaptive_q`` method: the whiteness law, or the bank of filters over q (``estimation.q_bank``)
ADAPTIVE_Q_TRACKER_METHODS = {"sdae-aq": "whiteness", "sdae-bank": "bank"}
#: every registered tracker variant: name -> the R estimator it runs
VARIANT_R_NAMES = {**IMM_TRACKER_NAMES, **ADAPTIVE_Q_TRACKER_NAMES}
#: the TrackerSettings fields each variant sets over the defaults
VARIANT_SETTINGS: dict[str, dict[str, Any]] = {
    **{n: {"motion_model": "imm"} for n in IMM_TRACKER_NAMES},
    **{n: {"adaptive_q": ADAPTIVE_Q_TRACKER_METHODS[n]} for n in ADAPTIVE_Q_TRACKER_NAMES},
}
# the bank predicts the planner's paths with its q0 member's covariance: its mixture's own is too tight for the MPC's
# margins (README, "Which tracker is the default")
VARIANT_SETTINGS["sdae-bank"]["adaptive_q_predictions"] = "nominal-member"
# and it updates with Huber's robust weight (README, "A robust update in the default"): offline it takes the heavy
# tails and clutter to the hindsight limit or below; online the gate (d = 3.03) leaves it 3.0 < d < 3.03
VARIANT_SETTINGS["sdae-bank"]["robust_update"] = "huber"
# and its members assume white, blue-ish (phi = -0.4) or pink-ish (phi = 0.7) AR(1) measurement noise, white with
# a lasting prior of 0.95 (README, "A bank over the noise's colour"): the likelihood then weighs the noise's colour
# and the motion together, where white-noise members took pink noise's slow part for motion
VARIANT_SETTINGS["sdae-bank"]["q_bank_noise_correlations"] = (-0.4, 0.0, 0.7)
VARIANT_SETTINGS["sdae-bank"]["q_bank_white_prior"] = 0.95
# and its members reach down to q0 / 2^20 (nearly constant velocity: noise-free straight lines and circles need
# them), under a lasting prior over q, Gaussian in log10 (q / q0) with 2.5 decades of spread and twice the weight at
# q0, so that the low members take weight only on long evidence (README, "A bank that reaches constant velocity")
VARIANT_SETTINGS["sdae-bank"]["q_bank_factors"] = (2.0**-20, 4.0)
VARIANT_SETTINGS["sdae-bank"]["q_bank_prior_decades"] = 2.5
VARIANT_SETTINGS["sdae-bank"]["q_bank_nominal_weight"] = 2.0
# and a track's first 5 updates move its members and weigh the noise's colour, but say nothing about q: under the
# nominal R the SDAE gives until its first window is full, innovations are as much about R as about q (README,
# "Holding back a track's first updates")
VARIANT_SETTINGS["sdae-bank"]["q_bank_evidence_after"] = 5
VARIANT_SETTINGS["sdae-bank"]["q_bank_early_evidence"] = "colour"


def network_r_name(name: str) -> str | None:
    """The network R estimator estimator ``name`` runs (its own, or that of the variant it names), else ``None``."""
    r_name = VARIANT_R_NAMES.get(name, name)
    return r_name if r_name in NETWORK_R_NAMES else None


def runs_network(name: str) -> bool:
    """Whether estimator ``name`` runs an SDAE/DAE network (and so takes a checkpoint)."""
    return network_r_name(name) is not None


def network_estimator_names() -> tuple[str, ...]:
    """The estimator names that take a checkpoint: the network R estimators and the variants of them."""
    return NETWORK_R_NAMES + tuple(n for n in VARIANT_R_NAMES if runs_network(n))


def _predictor_factory(cls_name: str) -> Callable[..., ObstacleEstimator]:
    def factory(**settings: Any) -> ObstacleEstimator:
        """The predictor ``cls_name`` of :mod:`estimation.predictors`; ``settings`` are its dataclass fields."""
        import estimation.predictors

        return getattr(estimation.predictors, cls_name)(**settings)

    return factory


def _tracker_factory(r_name: str, name: str | None = None, **defaults: Any) -> Callable[..., ObstacleEstimator]:
    def factory(r_settings: dict[str, Any] | None = None, **settings: Any) -> ObstacleEstimator:
        """The EKF tracker with ``r_name`` R estimation; ``settings`` are TrackerSettings fields (over ``defaults``)."""
        if r_name in NETWORK_R_NAMES:
            import estimation.sdae_r  # noqa: F401  (registers the network R estimators)
        from estimation.tracker import make_tracker

        tracker = make_tracker(r_name, r_settings, **{**defaults, **settings})
        if name is not None:  # a registered variant (sdae-imm, sdae-aq) says so in episode.json and the recording id
            tracker.name = f"ekf-{name}"
        return tracker

    return factory


ESTIMATORS: FactoryRegistry[ObstacleEstimator] = FactoryRegistry(
    "estimator",
    {
        "ground-truth": GroundTruthEstimator,
        **{n: _predictor_factory(c) for n, c in PREDICTOR_CLASSES.items()},
        **{n: _tracker_factory(n) for n in CLASSICAL_R_NAMES + NETWORK_R_NAMES},
        **{n: _tracker_factory(r, n, **VARIANT_SETTINGS[n]) for n, r in VARIANT_R_NAMES.items()},
    },
)
register_estimator = ESTIMATORS.register
estimator_names = ESTIMATORS.names
make_estimator = ESTIMATORS.make
