"""SDAE/DAE checkpoint files, read and written without torch: safetensors weights plus JSON metadata.

A checkpoint is one ``.safetensors`` file (the format of the ``safetensors`` library, read with its numpy API):
the network's weights as named tensors (the torch state-dict names ``encoders.<i>.weight``, ``encoders.<i>.bias``,
``output.weight``, ``output.bias``) and, in the file's metadata under ``"sdaenav"``, a JSON object with the format
marker and version, the project version, the architecture, the input normalisation, the noise calibration, the
training configuration and the training history.

Running the network needs only this module and numpy (:func:`read_inference_checkpoint`), so ``sdaenav run`` and
``sdaenav track`` never import torch (about a second of every start-up); training and the torch model
(:mod:`estimation.sdae`) build on the same payload. Format version 1 was a torch pickle (``.pt``): such a file is
refused with the function that converts it, :func:`estimation.sdae.convert_legacy_checkpoint`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimation.training_data import CENTERS, Normalisation

CHECKPOINT_FORMAT = "sdaenav-sdae-checkpoint"  # marker stored in every checkpoint
CHECKPOINT_FORMAT_VERSION = 2  # bump when the stored layout changes (2: safetensors + JSON; 1: torch pickle)
CHECKPOINT_DIR = Path(__file__).parent / "checkpoints"
#: checkpoint kind -> file name of the checkpoints shipped in ``estimation/checkpoints`` (trained at 0.1 s)
DEFAULT_CHECKPOINT_FILES: dict[str, str] = {
    "sdae": "sdae_default.safetensors",
    "dae": "dae_default.safetensors",
    "sdae-sgd": "sdae_sgd_default.safetensors",
}
REFERENCE_PERIOD_S = 0.1  # sample period of the DEFAULT_CHECKPOINT_FILES (the 10 Hz control tick) [s]
#: sample periods of the other shipped networks, file "<kind>_<period>s.safetensors" [s]: with 0.1 s a grid a factor
#: of about sqrt(2) apart, so no period from 0.085 to 0.95 s is more than about 1.2x from its network (README, "Sample
#: periods": a network 1.4x from a track's period already gave an R 1.5x too large, and the bank of filters over q
#: weighs its q under that R)
OTHER_PERIODS_S = (0.14, 0.2, 0.28, 0.4, 0.57, 0.8)
#: checkpoint kind -> {sample period it was trained at [s]: file name}: every shipped network, one per period
PERIOD_CHECKPOINT_FILES: dict[str, dict[float, str]] = {
    kind: {REFERENCE_PERIOD_S: name, **{p: name.replace("_default", f"_{p:g}s") for p in OTHER_PERIODS_S}}
    for kind, name in DEFAULT_CHECKPOINT_FILES.items()
}
MAX_PERIOD_RATIO = 2.0  # how much faster than its network a track may be sampled, as a factor, unwarned [-]
#: how much slower than its network a track may be sampled, unwarned [-]: just above the grid's half step, so only
#: periods beyond the longest network warn (at 1.4x above 0.8 s the R came out 3-6x too large at 5-10 cm noise)
MAX_LONGER_PERIOD_RATIO = 1.2
METADATA_KEY = "sdaenav"  # the safetensors metadata entry that holds the JSON payload
REQUIRED = ("architecture", "state_dict", "normalisation", "config")
#: estimator name -> the checkpoint kinds it runs under that name (a DAE is not run as ``sdae``, nor the reverse)
ESTIMATOR_CHECKPOINT_KINDS: dict[str, tuple[str, ...]] = {
    "sdae": ("sdae", "sdae-sgd"),
    "sdae-paper": ("sdae", "sdae-sgd"),
    "sdae-sgd": ("sdae-sgd",),
    "dae": ("dae",),
    "dae-paper": ("dae",),
}


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message is one line naming the file and the problem."""


@dataclass(frozen=True)
class NoiseCalibration:
    """Mean squared denoising residual d = S_nf - S_n of a trained net on held-out white noise, per sigma.

    A perfect denoiser would give E[d^2] = sigma^2. A real one fits part of the noise (E[d^2] < sigma^2 at large
    sigma) and leaves part of the motion (a floor at small sigma); the ``sdae`` R estimator inverts this curve.

    Attributes:
        sigma_m: (K,) increasing noise sigmas [m].
        mean_sq_residual_m2: (K,) E[mean over the window of d^2] per axis at each sigma [m^2].
        newest_sq_residual_m2: (K,) E[d^2] at the newest sample per axis at each sigma [m^2].
    """

    sigma_m: tuple[float, ...]
    mean_sq_residual_m2: tuple[float, ...]
    newest_sq_residual_m2: tuple[float, ...]


@dataclass(frozen=True)
class InferenceCheckpoint:
    """What running a network needs, read without torch.

    Attributes:
        layers: (weight (out, in), bias (out,)) float64 arrays of every layer, input to output.
        normalisation: input normalisation the network expects.
        calibration: white-noise residual curve, or ``None`` if the checkpoint has none.
        window: W, positions per input window (the network has 2W inputs).
        hidden: widths of the hidden layers.
        optimizer: the optimizer it was trained with ("adam" or "sgd").
        path: the file read.
        sample_period_s: sample period of the windows it was trained on [s] (``config.data.dt_s``; files that
            do not record it were trained at :data:`REFERENCE_PERIOD_S`).
    """

    layers: list[tuple[np.ndarray, np.ndarray]]
    normalisation: Normalisation
    calibration: NoiseCalibration | None
    window: int
    hidden: tuple[int, ...]
    optimizer: str
    path: Path
    sample_period_s: float = REFERENCE_PERIOD_S


# ----- files ---------------------------------------------------------------------------------------------------
def write_payload(payload: dict[str, Any], path: str | Path) -> Path:
    """Write a payload (``state_dict`` of arrays, the rest JSON-serialisable) as one safetensors file."""
    from safetensors.numpy import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {name: np.ascontiguousarray(np.asarray(v)) for name, v in payload["state_dict"].items()}
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    save_file(tensors, str(path), metadata={METADATA_KEY: json.dumps(meta)})
    return path


def read_payload(path: str | Path) -> dict[str, Any]:
    """The payload of a checkpoint file (``state_dict`` as numpy arrays), or :class:`CheckpointError`."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: file not found")
    try:
        with safe_open(str(path), framework="np") as f:
            meta = (f.metadata() or {}).get(METADATA_KEY)
            state = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except (SafetensorError, OSError, ValueError) as exc:
        why = _legacy_hint(path) or type(exc).__name__
        raise CheckpointError(f"checkpoint {path}: not an sdaenav SDAE checkpoint ({why})") from None
    try:
        payload = json.loads(meta) if meta is not None else None
    except json.JSONDecodeError:
        payload = None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path}: not an sdaenav SDAE checkpoint (no '{CHECKPOINT_FORMAT}' marker)")
    version = payload.get("format_version")
    if version != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {version}, this sdaenav reads version {CHECKPOINT_FORMAT_VERSION}"
        )
    payload["state_dict"] = state
    missing = set(REQUIRED) - payload.keys()
    if missing:
        raise CheckpointError(f"checkpoint {path}: missing entries {', '.join(sorted(missing))}")
    return payload


def _legacy_hint(path: Path) -> str:
    """A pointer to the converter when ``path`` looks like a format-1 torch checkpoint (a zip archive)."""
    with path.open("rb") as f:
        is_zip = f.read(4) == b"PK\x03\x04"
    if not is_zip:
        return ""
    return (
        "a format-1 torch checkpoint; convert it with estimation.sdae.convert_legacy_checkpoint(OLD, "
        "NEW.safetensors) or retrain with sdaenav train"
    )


# ----- validation ----------------------------------------------------------------------------------------------
def expected_weight_shapes(n_inputs: int, hidden: tuple[int, ...]) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every weight of a stacked autoencoder with these sizes (the torch state-dict layout)."""
    widths = (n_inputs, *hidden)
    shapes: dict[str, tuple[int, ...]] = {}
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        shapes[f"encoders.{i}.weight"], shapes[f"encoders.{i}.bias"] = (b, a), (b,)
    shapes["output.weight"], shapes["output.bias"] = (n_inputs, widths[-1]), (n_inputs,)
    return shapes


def architecture(path: Path, payload: dict[str, Any]) -> tuple[int, tuple[int, ...]]:
    """(n_inputs, hidden widths) of a payload, checked."""
    arch = payload["architecture"]
    try:
        n_inputs, hidden = int(arch["n_inputs"]), tuple(int(h) for h in arch["hidden"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: invalid architecture {arch!r} ({exc})") from None
    if n_inputs < 2 or not hidden or min(hidden) < 1:
        raise CheckpointError(f"checkpoint {path}: invalid architecture {arch!r}")
    return n_inputs, hidden


def checked_layers(path: Path, payload: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The weights as numpy layers, every name and shape checked against the architecture, finite, not all zero."""
    n_inputs, hidden = architecture(path, payload)
    expected = expected_weight_shapes(n_inputs, hidden)
    stored = payload["state_dict"]
    if set(stored) != set(expected):
        diff = sorted(set(stored) ^ set(expected))
        raise CheckpointError(f"checkpoint {path}: weights {diff} do not match the architecture {list(hidden)}")
    for name, shape in expected.items():
        got = tuple(np.shape(stored[name]))
        if got != shape:
            raise CheckpointError(
                f"checkpoint {path}: weight {name!r} has shape {got}, the architecture expects {shape}"
            )
    for name, values in stored.items():
        values = np.asarray(values, dtype=float)
        if not np.all(np.isfinite(values)):
            raise CheckpointError(f"checkpoint {path}: weight {name!r} holds NaN or infinite values")
        if name.endswith("weight") and not np.abs(values).sum() > 0:
            raise CheckpointError(f"checkpoint {path}: weight {name!r} is all zero (an untrained or damaged network)")
    names = [f"encoders.{i}" for i in range(len(hidden))] + ["output"]
    return [(np.asarray(stored[f"{n}.weight"], float), np.asarray(stored[f"{n}.bias"], float)) for n in names]


def normalisation_and_calibration(path: Path, payload: dict[str, Any]) -> tuple[Normalisation, NoiseCalibration | None]:
    """The input normalisation (finite positive scale) and the calibration curve (finite, positive, increasing)."""
    try:
        norm = Normalisation(**payload["normalisation"])
        calib_dict = payload.get("calibration")
        calib = None if calib_dict is None else NoiseCalibration(**{k: tuple(v) for k, v in calib_dict.items()})
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: invalid settings ({exc})") from None
    scale = norm.scale_m if isinstance(norm.scale_m, int | float) else np.nan
    if not (np.isfinite(scale) and scale > 0) or norm.center not in CENTERS:
        raise CheckpointError(f"checkpoint {path}: invalid normalisation (center {norm.center!r}, scale_m "
                              f"{norm.scale_m!r}; expected one of {', '.join(map(repr, CENTERS))} and a positive "
                              "finite scale)")  # fmt: skip
    if calib is None:
        return norm, None
    curves = (calib.sigma_m, calib.mean_sq_residual_m2, calib.newest_sq_residual_m2)
    try:
        values = np.asarray(curves, dtype=float) if len({len(c) for c in curves}) == 1 else np.zeros((3, 0))
    except (TypeError, ValueError):
        values = np.zeros((3, 0))
    if values.shape[1] < 2 or not (np.all(np.isfinite(values)) and np.all(values > 0)):
        raise CheckpointError(f"checkpoint {path}: invalid noise calibration (expected at least two finite positive "
                              "values per curve, of equal lengths)")  # fmt: skip
    if np.any(np.diff(values[0]) <= 0):
        raise CheckpointError(f"checkpoint {path}: invalid noise calibration (sigmas not increasing)")
    return norm, calib


def kind_of(hidden: tuple[int, ...], optimizer: str) -> str:
    """What a checkpoint holds: ``"dae"`` (one hidden layer), ``"sdae-sgd"`` (stacked, SGD) or ``"sdae"``."""
    if len(hidden) == 1:
        return "dae"
    return "sdae-sgd" if optimizer == "sgd" else "sdae"


def check_kind(path: Path, hidden: tuple[int, ...], optimizer: str, estimator: str) -> None:
    """Refuse a checkpoint of another kind than ``estimator`` runs (a DAE given to ``sdae``, ...)."""
    kind = kind_of(hidden, optimizer)
    expected = ESTIMATOR_CHECKPOINT_KINDS.get(estimator)
    if expected is not None and kind not in expected:
        layers = len(hidden)
        raise CheckpointError(
            f"checkpoint {path}: a {kind} checkpoint ({layers} hidden layer{'s' * (layers > 1)}, "
            f"{optimizer}); estimator {estimator!r} needs a checkpoint of kind {' or '.join(expected)}"
        )


def read_inference_checkpoint(path: str | Path, estimator: str | None = None) -> InferenceCheckpoint:
    """Read and validate what running the network needs (no torch); with ``estimator``, check the kind too."""
    path = Path(path)
    payload = read_payload(path)
    layers = checked_layers(path, payload)
    n_inputs, hidden = architecture(path, payload)
    norm, calib = normalisation_and_calibration(path, payload)
    config = payload["config"]
    window = config.get("window") if isinstance(config, dict) else None
    optimizer = config.get("optimizer", "adam") if isinstance(config, dict) else "adam"
    if not isinstance(window, int) or 2 * window != n_inputs:
        raise CheckpointError(f"checkpoint {path}: window {window!r} does not match the {n_inputs} network inputs")
    if estimator is not None:
        check_kind(path, hidden, str(optimizer), estimator)
    period = trained_period_s(path, config)
    return InferenceCheckpoint(layers, norm, calib, window, hidden, str(optimizer), path, period)


def trained_period_s(path: Path, config: Any) -> float:
    """Sample period [s] a checkpoint's network was trained at: its ``config.data.dt_s`` (default 0.1 s)."""
    data = config.get("data") if isinstance(config, dict) else None
    period = data.get("dt_s", REFERENCE_PERIOD_S) if isinstance(data, dict) else REFERENCE_PERIOD_S
    if isinstance(period, bool) or not isinstance(period, int | float) or not (np.isfinite(period) and period > 0):
        raise CheckpointError(f"checkpoint {path}: invalid training sample period data.dt_s {period!r} (expected > 0)")
    return float(period)


def default_checkpoint_path(kind: str = "sdae") -> Path:
    """Path of the checkpoint shipped for ``kind`` (``"sdae"``, ``"dae"`` or ``"sdae-sgd"``)."""
    try:
        return CHECKPOINT_DIR / DEFAULT_CHECKPOINT_FILES[kind]
    except KeyError:
        raise ValueError(
            f"unknown checkpoint kind {kind!r}; expected one of: {', '.join(DEFAULT_CHECKPOINT_FILES)}"
        ) from None


def default_checkpoint_paths(kind: str = "sdae") -> dict[float, Path]:
    """Sample period [s] -> path of every checkpoint shipped for ``kind``, one network per period."""
    if kind not in PERIOD_CHECKPOINT_FILES:
        default_checkpoint_path(kind)  # raises the unknown-kind error
    return {period: CHECKPOINT_DIR / name for period, name in sorted(PERIOD_CHECKPOINT_FILES[kind].items())}


def nearest_period(periods: tuple[float, ...], period_s: float) -> int:
    """Index of the period of ``periods`` nearest to ``period_s`` on a log scale (the smaller one on a tie).

    This is how a track picks its network: with networks at 0.1 and 0.4 s only, tracks sampled faster than every
    0.2 s (their geometric mean) would get the 0.1 s one. ``periods`` are increasing. A period that is not a positive
    number (times that do not advance) counts as :data:`REFERENCE_PERIOD_S`.
    """
    if not (np.isfinite(period_s) and period_s > 0):
        period_s = REFERENCE_PERIOD_S
    distance = [abs(np.log(period_s / p)) for p in periods]
    return int(np.argmin(np.round(distance, 12)))
