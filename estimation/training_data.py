"""Training data of the (stacked) denoising autoencoder: clean 2-D trajectories, noise, windows.

The paper (Sec. 4.1) trains on 5000 noise-free samples of a mobile robot's data with white and coloured noise
added. Here the clean targets come from small motion models (constant velocity, unicycle with varying v and
omega, circular, stop-and-go) and, optionally, from real ETH/UCY pedestrian tracks; every trajectory gets one
noise kind (white, pink, brown, blue) and one sigma drawn log-uniformly over a range, so the network learns to
denoise across noise levels. The noise runs along the whole trajectory before it is cut into windows, so a
window sees a slice of a continuing coloured process, as it will online.

Windows are normalised to be translation invariant: the *noisy* window's mean is subtracted from both the
noisy input and the clean target, and both are divided by a fixed scale [m] (stored in the checkpoint).
A window of W positions is flattened as ``[x_0, y_0, x_1, y_1, ..., x_{W-1}, y_{W-1}]`` (oldest first).

All randomness comes from an injected ``numpy.random.Generator``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimation.noise import NOISE_ALPHA, colored_noise

DT_S = 0.1  # default sample period of the generated trajectories [s] (the 10 Hz control tick)
SPEED_RANGE_MPS = (0.2, 1.5)  # speeds of the generated obstacles [m/s]
CENTERS = ("mean", "last", "line", "quadratic")  # window centrings a network can be trained with (Normalisation.center)
ETH_FRAME_PERIOD_S = 0.4  # frame period of the ETH/UCY text files [s] ...
BIWI_ETH_FRAME_PERIOD_S = 0.667  # ... except biwi_eth.txt, whose rows are really ~0.667 s apart [s]

#: the motion models of :func:`clean_trajectories`
MOTION_MODELS: tuple[str, ...] = ("constant-velocity", "unicycle", "circular", "stop-and-go")


@dataclass(frozen=True)
class TrainingDataConfig:
    """How the training windows are made (everything except their number and length).

    Attributes:
        dt_s: sample period of the trajectories [s].
        speed_range_mps: (min, max) obstacle speed [m/s].
        sigma_range_m: (min, max) noise standard deviation [m], drawn log-uniformly per trajectory.
        noise_kinds: noise kinds drawn with equal probability per trajectory (see ``estimation.noise``).
        motion_models: motion models drawn with equal probability per trajectory (see ``MOTION_MODELS``).
        trajectory_samples: length of each generated trajectory [samples]; windows are cut from it.
        windows_per_trajectory: windows cut (at random starts) from each trajectory.
        eth_ucy_files: ETH/UCY text files (paths) whose pedestrian tracks are added to the clean motion.
        eth_ucy_fraction: fraction of the windows taken from the ETH/UCY tracks (when files are given).
        center: ``"mean"`` subtracts the noisy window's mean, ``"last"`` its newest sample, ``"line"`` its
            least-squares straight line and ``"quadratic"`` (the default) its least-squares parabola (per axis,
            over the sample index: motion at any constant velocity, or acceleration, becomes the same input).
        scale_m: divisor applied after centring [m]; ``None`` = the RMS of the centred noisy inputs.
    """

    dt_s: float = DT_S
    speed_range_mps: tuple[float, float] = SPEED_RANGE_MPS
    sigma_range_m: tuple[float, float] = (0.01, 0.5)
    noise_kinds: tuple[str, ...] = ("white", "pink", "brown", "blue")
    motion_models: tuple[str, ...] = MOTION_MODELS
    trajectory_samples: int = 40
    windows_per_trajectory: int = 4
    eth_ucy_files: tuple[str, ...] = ()
    eth_ucy_fraction: float = 0.25
    center: str = "quadratic"
    scale_m: float | None = None

    def __post_init__(self):
        """Validate the fields (a bad value raises ``ValueError`` naming it)."""
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0 s, got {self.dt_s}")
        lo, hi = self.sigma_range_m
        if not 0 < lo <= hi:
            raise ValueError(f"sigma_range_m must be 0 < min <= max [m], got {self.sigma_range_m}")
        for kind in self.noise_kinds:
            if kind not in NOISE_ALPHA:
                raise ValueError(f"unknown noise kind {kind!r}; expected one of: {', '.join(NOISE_ALPHA)}")
        for model in self.motion_models:
            if model not in MOTION_MODELS:
                raise ValueError(f"unknown motion model {model!r}; expected one of: {', '.join(MOTION_MODELS)}")
        if self.center not in CENTERS:
            raise ValueError(f"center must be one of {', '.join(map(repr, CENTERS))}, got {self.center!r}")
        if not 0.0 <= self.eth_ucy_fraction <= 1.0:
            raise ValueError(f"eth_ucy_fraction must be in [0, 1], got {self.eth_ucy_fraction}")


@dataclass(frozen=True)
class Normalisation:
    """Input normalisation of a denoiser: centre each window, then divide by ``scale_m``.

    Attributes:
        center: ``"mean"`` (the noisy window's mean), ``"last"`` (its newest sample), ``"line"`` or
            ``"quadratic"`` (its least-squares straight line or parabola per axis).
        scale_m: divisor after centring [m].
    """

    center: str
    scale_m: float

    def offsets(self, noisy: np.ndarray) -> np.ndarray:
        """Per-window offset [m] of noisy windows shaped (..., W, 2): (..., 1, 2), or (..., W, 2) for a fitted curve."""
        if self.center == "last":
            return noisy[..., -1:, :]
        if self.center in POLYNOMIAL_DEGREE:
            return np.einsum("ij,...jk->...ik", polynomial_projection(noisy.shape[-2], POLYNOMIAL_DEGREE[self.center]),
                             noisy)  # fmt: skip
        return noisy.mean(axis=-2, keepdims=True)


POLYNOMIAL_DEGREE = {"line": 1, "quadratic": 2}  # centrings that take out a least-squares polynomial


def polynomial_projection(window: int, degree: int) -> np.ndarray:
    """(W, W) least-squares projection onto the polynomials of ``degree`` in the sample index k = 0..W-1."""
    k = np.arange(window) - (window - 1) / 2.0  # centred, for a well-conditioned basis
    basis = np.vander(k, degree + 1, increasing=True)
    return basis @ np.linalg.solve(basis.T @ basis, basis.T)


@dataclass(frozen=True)
class TrainingWindows:
    """Windows for training or evaluation, already normalised.

    Attributes:
        noisy: (N, 2W) float32 normalised noisy inputs.
        clean: (N, 2W) float32 normalised clean targets (same offset and scale as ``noisy``).
        sigma_m: (N,) noise sigma of each window [m].
        kind: (N,) noise kind of each window.
        normalisation: the normalisation applied.
    """

    noisy: np.ndarray
    clean: np.ndarray
    sigma_m: np.ndarray
    kind: np.ndarray
    normalisation: Normalisation


# ---------------------------------------------------------------------------------------------------------------
# Clean motion models (pure, vectorised over trajectories)
# ---------------------------------------------------------------------------------------------------------------


def _integrate_unicycle(v: np.ndarray, omega: np.ndarray, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    """Positions (n, L, 2) of x_{k+1} = x_k + v_k cos(theta_k) dt, theta_{k+1} = theta_k + omega_k dt.

    Starts at a uniform random point in a 10 m square with a uniform random heading.
    """
    n, length = v.shape
    theta0 = rng.uniform(-np.pi, np.pi, size=(n, 1))
    theta = theta0 + np.concatenate([np.zeros((n, 1)), np.cumsum(omega[:, :-1] * dt_s, axis=1)], axis=1)
    steps = np.stack([v * np.cos(theta), v * np.sin(theta)], axis=-1) * dt_s
    start = rng.uniform(-5.0, 5.0, size=(n, 1, 2))
    return start + np.concatenate([np.zeros((n, 1, 2)), np.cumsum(steps[:, :-1], axis=1)], axis=1)


def _smooth_random(n: int, length: int, dt_s: float, tau_s: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance first-order Gauss-Markov sequences (n, length) with correlation time ``tau_s`` [s]."""
    a = np.exp(-dt_s / tau_s)
    out = np.empty((n, length))
    out[:, 0] = rng.standard_normal(n)
    kicks = rng.standard_normal((n, length)) * np.sqrt(1.0 - a * a)
    for k in range(1, length):
        out[:, k] = a * out[:, k - 1] + kicks[:, k]
    return out


def constant_velocity_trajectories(
    n: int, length: int, dt_s: float, speed_range_mps: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Straight lines at constant speed: p_k = p_0 + k dt v (n, length, 2) [m]."""
    v = np.repeat(rng.uniform(*speed_range_mps, size=(n, 1)), length, axis=1)
    return _integrate_unicycle(v, np.zeros_like(v), dt_s, rng)


def unicycle_trajectories(
    n: int, length: int, dt_s: float, speed_range_mps: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Unicycle (eq. 8) driven by smoothly varying v (within the range) and omega (|omega| <~ 1 rad/s)."""
    lo, hi = speed_range_mps
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    v = np.clip(mid + half * _smooth_random(n, length, dt_s, 3.0, rng), lo, hi)
    omega = 0.5 * _smooth_random(n, length, dt_s, 2.0, rng)
    return _integrate_unicycle(v, omega, dt_s, rng)


def circular_trajectories(
    n: int, length: int, dt_s: float, speed_range_mps: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Circles of radius 1-5 m at constant speed, either direction: omega = +-v / radius."""
    v = rng.uniform(*speed_range_mps, size=(n, 1))
    radius = rng.uniform(1.0, 5.0, size=(n, 1))
    omega = rng.choice([-1.0, 1.0], size=(n, 1)) * v / radius
    return _integrate_unicycle(np.repeat(v, length, axis=1), np.repeat(omega, length, axis=1), dt_s, rng)


def stop_and_go_trajectories(
    n: int, length: int, dt_s: float, speed_range_mps: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Straight motion whose speed switches between 0 and a cruise speed with 0.5 s linear ramps."""
    cruise = rng.uniform(*speed_range_mps, size=(n, 1))
    t = np.arange(length) * dt_s
    period_s = rng.uniform(1.5, 4.0, size=(n, 1))
    phase = rng.uniform(0.0, 1.0, size=(n, 1))
    # triangle wave in [0, 1] clipped to ramps: 0 = stopped, 1 = cruising
    cycle = ((t[None, :] / period_s + phase) % 1.0) * period_s
    ramp_s = 0.5
    gate = np.clip(np.minimum(cycle, 0.5 * period_s + ramp_s - cycle) / ramp_s, 0.0, 1.0)
    v = cruise * gate
    return _integrate_unicycle(v, np.zeros_like(v), dt_s, rng)


_GENERATORS = {
    "constant-velocity": constant_velocity_trajectories,
    "unicycle": unicycle_trajectories,
    "circular": circular_trajectories,
    "stop-and-go": stop_and_go_trajectories,
}


def clean_trajectories(
    model: str,
    n: int,
    length: int,
    rng: np.random.Generator,
    dt_s: float = DT_S,
    speed_range_mps: tuple[float, float] = SPEED_RANGE_MPS,
) -> np.ndarray:
    """``n`` clean trajectories (n, length, 2) [m] of the motion model called ``model``."""
    try:
        generator = _GENERATORS[model]
    except KeyError:
        raise ValueError(f"unknown motion model {model!r}; expected one of: {', '.join(MOTION_MODELS)}") from None
    return generator(n, length, dt_s, speed_range_mps, rng)


# ---------------------------------------------------------------------------------------------------------------
# ETH/UCY pedestrians
# ---------------------------------------------------------------------------------------------------------------


def eth_ucy_frame_period_s(path: str | Path) -> float:
    """Frame period [s] of an ETH/UCY file: 0.667 s for ``biwi_eth.txt``, 0.4 s for the others."""
    return BIWI_ETH_FRAME_PERIOD_S if Path(path).name == "biwi_eth.txt" else ETH_FRAME_PERIOD_S


def read_eth_ucy(path: str | Path, frame_period_s: float | None = None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Read a tab-separated ``frame ped x y`` file into {ped_id: (times_s (n,), xy_m (n, 2))}, time-sorted.

    Time is ``frame * frame_period_s / 10`` (frame ids step by 10 per frame); ``frame_period_s`` defaults to
    :func:`eth_ucy_frame_period_s`. Raises ``ValueError`` naming the file for a malformed table.
    """
    path = Path(path)
    period = eth_ucy_frame_period_s(path) if frame_period_s is None else frame_period_s
    try:
        table = np.loadtxt(path, dtype=float, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: not an ETH/UCY 'frame ped x y' table ({exc})") from None
    if table.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 tab-separated columns 'frame ped x y', got {table.shape[1]}")
    tracks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for ped in np.unique(table[:, 1]):
        rows = table[table[:, 1] == ped]
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        tracks[int(ped)] = (rows[:, 0] * period / 10.0, rows[:, 2:4].copy())
    return tracks


def eth_ucy_segments(files: Sequence[str | Path], length: int, dt_s: float) -> np.ndarray:
    """Every pedestrian track of ``files`` resampled to ``dt_s`` (cubic spline) and cut into segments.

    Returns (n, length, 2) [m] non-overlapping segments; tracks shorter than ``length`` samples are dropped.
    """
    from scipy.interpolate import CubicSpline

    segments = []
    for file in files:
        for times, xy in read_eth_ucy(file).values():
            if len(times) < 4:
                continue
            t_new = np.arange(times[0], times[-1], dt_s)
            if len(t_new) < length:
                continue
            resampled = CubicSpline(times, xy, axis=0)(t_new)
            n_seg = len(t_new) // length
            segments.append(resampled[: n_seg * length].reshape(n_seg, length, 2))
    if not segments:
        return np.empty((0, length, 2))
    return np.concatenate(segments)


# ---------------------------------------------------------------------------------------------------------------
# Noise, windows, normalisation
# ---------------------------------------------------------------------------------------------------------------


def _clean_pool(n_traj: int, config: TrainingDataConfig, rng: np.random.Generator) -> np.ndarray:
    """Clean trajectories (n_traj, L, 2): the motion-model mix plus the ETH/UCY share."""
    length = config.trajectory_samples
    n_eth = 0
    eth = np.empty((0, length, 2))
    if config.eth_ucy_files and config.eth_ucy_fraction > 0:
        eth = eth_ucy_segments(config.eth_ucy_files, length, config.dt_s)
        n_eth = min(len(eth), round(config.eth_ucy_fraction * n_traj))
        eth = eth[rng.permutation(len(eth))[:n_eth]]
    models = rng.choice(len(config.motion_models), size=n_traj - n_eth)
    parts = [eth]
    for i, model in enumerate(config.motion_models):
        count = int(np.sum(models == i))
        if count:
            parts.append(clean_trajectories(model, count, length, rng, config.dt_s, config.speed_range_mps))
    pool = np.concatenate(parts)
    return pool[rng.permutation(len(pool))]


def add_noise(clean: np.ndarray, sigma_m: np.ndarray, kinds: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of trajectories (n, L, 2): clean + sigma_i * colored_noise(kind_i), independent per axis."""
    noisy = clean.copy()
    for kind in np.unique(kinds):
        idx = np.flatnonzero(kinds == kind)
        # noise runs along the time axis: draw (n, 2, L) and move time back to axis 1
        noise = colored_noise(str(kind), (len(idx), 2, clean.shape[1]), rng).transpose(0, 2, 1)
        noisy[idx] += sigma_m[idx, None, None] * noise
    return noisy


def cut_windows(
    trajectories: np.ndarray, window: int, per_trajectory: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Window starts and trajectory indices: ``per_trajectory`` random starts in each trajectory."""
    n, length = trajectories.shape[:2]
    if length < window:
        raise ValueError(f"trajectories of {length} samples are shorter than the window of {window}")
    starts = rng.integers(0, length - window + 1, size=(n, per_trajectory))
    traj_idx = np.repeat(np.arange(n), per_trajectory)
    return traj_idx, starts.ravel()


def normalise_windows(noisy: np.ndarray, clean: np.ndarray | None, normalisation: Normalisation):
    """Centre and scale windows (N, W, 2); returns flattened (N, 2W) float32 noisy [and clean] arrays."""
    offset = normalisation.offsets(noisy)
    n = noisy.shape[0]
    x = ((noisy - offset) / normalisation.scale_m).reshape(n, -1).astype(np.float32)
    if clean is None:
        return x, None
    y = ((clean - offset) / normalisation.scale_m).reshape(n, -1).astype(np.float32)
    return x, y


@dataclass(frozen=True)
class CleanWindows:
    """Clean trajectories, their noise labels and where the windows sit; noise is drawn by :meth:`draw`.

    Attributes:
        trajectories: (n_traj, L, 2) clean trajectories [m].
        sigma_m: (n_traj,) noise sigma of each trajectory [m].
        kind: (n_traj,) noise kind of each trajectory.
        traj_idx: (N,) trajectory of each window.
        starts: (N,) first sample of each window.
        window: positions per window W.
    """

    trajectories: np.ndarray
    sigma_m: np.ndarray
    kind: np.ndarray
    traj_idx: np.ndarray
    starts: np.ndarray
    window: int

    def draw(self, rng: np.random.Generator, normalisation: Normalisation) -> TrainingWindows:
        """Fresh noise on every trajectory, cut into the windows and normalised."""
        noisy_traj = add_noise(self.trajectories, self.sigma_m, self.kind, rng)
        steps = self.starts[:, None] + np.arange(self.window)[None, :]
        clean_w = self.trajectories[self.traj_idx[:, None], steps]
        noisy_w = noisy_traj[self.traj_idx[:, None], steps]
        x, y = normalise_windows(noisy_w, clean_w, normalisation)
        return TrainingWindows(x, y, self.sigma_m[self.traj_idx], self.kind[self.traj_idx], normalisation)

    def fit_normalisation(self, config: TrainingDataConfig, rng: np.random.Generator) -> Normalisation:
        """``config``'s centre and scale, or the RMS of centred noisy windows (two significant digits)."""
        if config.scale_m is not None:
            return Normalisation(config.center, config.scale_m)
        raw = self.draw(rng, Normalisation(config.center, 1.0))
        return Normalisation(config.center, float(f"{np.sqrt(np.mean(raw.noisy.astype(float) ** 2)):.2g}"))


def make_clean_windows(
    n_samples: int, window: int, config: TrainingDataConfig, rng: np.random.Generator
) -> CleanWindows:
    """Clean trajectories with per-trajectory sigma (log-uniform) and kind, and ``n_samples`` window places."""
    if n_samples < 1 or window < 2:
        raise ValueError(f"need n_samples >= 1 and window >= 2, got {n_samples} and {window}")
    if config.trajectory_samples < window:
        raise ValueError(f"trajectory_samples {config.trajectory_samples} is shorter than the window {window}")
    per = config.windows_per_trajectory
    n_traj = -(-n_samples // per)
    clean_traj = _clean_pool(n_traj, config, rng)
    lo, hi = config.sigma_range_m
    sigma = np.exp(rng.uniform(np.log(lo), np.log(hi), size=n_traj))
    kinds = np.asarray(config.noise_kinds)[rng.integers(0, len(config.noise_kinds), size=n_traj)]
    traj_idx, starts = cut_windows(clean_traj, window, per, rng)
    return CleanWindows(clean_traj, sigma, kinds, traj_idx[:n_samples], starts[:n_samples], window)


def make_training_windows(
    n_samples: int,
    window: int,
    config: TrainingDataConfig,
    rng: np.random.Generator,
    normalisation: Normalisation | None = None,
) -> TrainingWindows:
    """``n_samples`` normalised (noisy, clean) windows of ``window`` positions with their sigma/kind labels.

    ``normalisation`` fixes centre and scale (pass the training set's for held-out data); ``None`` takes
    ``config.center`` and ``config.scale_m`` or, when that is ``None``, the RMS of the centred noisy windows
    rounded to two significant digits.
    """
    clean = make_clean_windows(n_samples, window, config, rng)
    norm = normalisation if normalisation is not None else clean.fit_normalisation(config, rng)
    return clean.draw(rng, norm)


def fixed_noise_windows(
    n_samples: int,
    window: int,
    sigma_m: float,
    kind: str,
    config: TrainingDataConfig,
    rng: np.random.Generator,
    normalisation: Normalisation,
) -> TrainingWindows:
    """Like :func:`make_training_windows` but every window has the same noise ``kind`` and ``sigma_m``."""
    fixed = TrainingDataConfig(
        dt_s=config.dt_s,
        speed_range_mps=config.speed_range_mps,
        sigma_range_m=(sigma_m, sigma_m),
        noise_kinds=(kind,),
        motion_models=config.motion_models,
        trajectory_samples=config.trajectory_samples,
        windows_per_trajectory=config.windows_per_trajectory,
        eth_ucy_files=config.eth_ucy_files,
        eth_ucy_fraction=config.eth_ucy_fraction,
        center=normalisation.center,
        scale_m=normalisation.scale_m,
    )
    return make_training_windows(n_samples, window, fixed, rng, normalisation)
