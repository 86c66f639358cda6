"""Stacked denoising autoencoder (SDAE) of Hassan & Saleem 2022, Sec. 3.1.1: models, training, checkpoints.

Architecture. A window of W noisy positions (2W numbers, normalised, see ``estimation.training_data``) goes
through sigmoid hidden layers (paper: two of 20 units) to a *linear* output layer of 2W numbers: the denoised
window. The paper uses sigmoid on all layers (MATLAB), which only fits targets squashed into (0, 1); the
targets here are centred, scaled positions of either sign, so the output layer is linear (eq. 17 with
f_d = identity). The DAE baseline of the paper ("Kalman filter using DAE") is the one-hidden-layer case,
``hidden=(20,)``.

Training (Algorithm 1, eq. 18-19, Vincent et al. 2010, adapted to denoising of a signal):

1. Pre-train layer by layer. DAE 1 maps noisy windows to clean windows through its 20 sigmoid units
   (h = sigmoid(W_ih a_noisy + b_ih), a_e = W_ho h + b_ho, loss ||a_clean - a_e||^2). DAE k > 1 takes the
   features h_{k-1} of the *noisy* windows (the data's own corruption) and reconstructs the features of the
   *clean* windows through a sigmoid decoder, i.e. it denoises in feature space.
2. Stack the encoders; the linear output layer starts from the least-squares map from the top features to
   the clean windows (closed form, so stacking needs no extra training pass).
3. Fine-tune the whole stack end to end on noisy -> clean with the MSE loss, Adam (Table 1: lr 0.02, 100
   epochs, batches of 100, 5000 samples) or SGD with momentum.

Two defaults go beyond the paper, both switchable in :class:`TrainingConfig`: fresh noise is drawn on the 5000
clean windows every epoch (``resample_noise``; with one fixed noisy copy the net over-fits: validation loss
0.34 vs 0.15), and each window's squared error is divided by its sigma^2 (``loss_weighting``). Plain MSE over
sigmas spanning 0.01-0.5 m is dominated by the noisiest windows and leaves a ~3 cm motion residual on clean
input; weighted, that floor drops to ~1 cm, which is what lets the residual measure small noise levels.

``init="ga"`` (Fig. 7) first runs a small genetic algorithm (implemented here in numpy: tournament selection,
blend crossover, Gaussian mutation, elitism) over each DAE's initial parameter vector with its pre-training
loss on a subset as the fitness, and starts gradient training from the fittest vector. It is written by hand
because the GA libraries on PyPI draw from global generators (pygad seeds ``numpy.random`` and ``random``
globally, DEAP uses the ``random`` module), which breaks this project's injected-randomness rule.

Everything random comes from ``config.seed`` through a ``numpy.random.Generator`` and a ``torch.Generator``;
training on CPU is deterministic for a seed (at a fixed torch thread count).

Sample periods. A network is trained on windows sampled every ``config.data.dt_s`` and serves tracks sampled at
about that period (:mod:`estimation.sdae_r` picks one per track). The shipped networks, at 0.1, 0.14, 0.2, 0.28,
0.4, 0.57 and 0.8 s for each kind (:func:`default_training_configs`), are rewritten, bit for bit, by::

    python -c "import torch; torch.set_num_threads(1); from estimation import sdae; sdae.train_default_checkpoints()"

(about 12 minutes on one core, under 2 minutes per period; ``periods_s=(0.4,)`` trains only the 0.4 s ones).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from estimation.sdae_checkpoint import (  # noqa: F401 - re-exported: the checkpoint API lives there, torch-free
    CHECKPOINT_DIR,
    CHECKPOINT_FORMAT,
    CHECKPOINT_FORMAT_VERSION,
    DEFAULT_CHECKPOINT_FILES,
    ESTIMATOR_CHECKPOINT_KINDS,
    PERIOD_CHECKPOINT_FILES,
    REFERENCE_PERIOD_S,
    CheckpointError,
    InferenceCheckpoint,
    NoiseCalibration,
    checked_layers,
    default_checkpoint_path,
    default_checkpoint_paths,
    kind_of,
    normalisation_and_calibration,
    read_inference_checkpoint,
    read_payload,
    write_payload,
)
from estimation.training_data import (
    CleanWindows,
    Normalisation,
    TrainingDataConfig,
    fixed_noise_windows,
    make_clean_windows,
)

#: noise sigmas [m] at which a trained denoiser's residual is calibrated (white noise)
CALIBRATION_SIGMAS_M: tuple[float, ...] = tuple(float(s) for s in np.geomspace(0.002, 1.0, 19))


# ---------------------------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------------------------


def _glorot_(layer: nn.Linear, generator: torch.Generator) -> None:
    """Glorot-uniform weights (suited to sigmoid units) and zero biases, drawn from ``generator``."""
    fan_out, fan_in = layer.weight.shape
    bound = float(np.sqrt(6.0 / (fan_in + fan_out)))
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound, generator=generator)
        layer.bias.zero_()


class DenoisingAutoencoder(nn.Module):
    """One DAE: h = sigmoid(W_ih a + b_ih) (eq. 16), a_e = f_d(W_ho h + b_ho) (eq. 17).

    Args:
        n_inputs: size of the input a.
        n_hidden: number of sigmoid hidden units.
        n_outputs: size of the output a_e (default ``n_inputs``).
        output_activation: f_d, ``"linear"`` (positions) or ``"sigmoid"`` (features of a lower layer).
        generator: torch generator for the initial weights (``None`` = seed 0).
    """

    def __init__(
        self,
        n_inputs: int,
        n_hidden: int,
        n_outputs: int | None = None,
        output_activation: str = "linear",
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if output_activation not in ("linear", "sigmoid"):
            raise ValueError(f"output_activation must be 'linear' or 'sigmoid', got {output_activation!r}")
        self.encoder = nn.Linear(n_inputs, n_hidden)
        self.decoder = nn.Linear(n_hidden, n_outputs or n_inputs)
        self.output_activation = output_activation
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        _glorot_(self.encoder, gen)
        _glorot_(self.decoder, gen)

    def encode(self, a: torch.Tensor) -> torch.Tensor:
        """Hidden features h = sigmoid(W_ih a + b_ih)."""
        return torch.sigmoid(self.encoder(a))

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        """Reconstruction a_e = f_d(W_ho h + b_ho)."""
        out = self.decoder(self.encode(a))
        return torch.sigmoid(out) if self.output_activation == "sigmoid" else out


class StackedDenoisingAutoencoder(nn.Module):
    """Stacked encoders with sigmoid units and a linear output layer: noisy window -> denoised window.

    Args:
        n_inputs: input and output size (2W for a window of W positions).
        hidden: widths of the sigmoid hidden layers (paper: (20, 20); the DAE baseline: (20,)).
        generator: torch generator for the initial weights (``None`` = seed 0).
    """

    def __init__(self, n_inputs: int, hidden: tuple[int, ...] = (20, 20), generator: torch.Generator | None = None):
        super().__init__()
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must list at least one positive layer width, got {hidden}")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        widths = (n_inputs, *hidden)
        self.n_inputs = n_inputs
        self.hidden = tuple(int(h) for h in hidden)
        self.encoders = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.output = nn.Linear(widths[-1], n_inputs)
        for layer in (*self.encoders, self.output):
            _glorot_(layer, gen)

    def features(self, x: torch.Tensor, depth: int | None = None) -> torch.Tensor:
        """Output of the first ``depth`` sigmoid encoders (all of them by default)."""
        for layer in list(self.encoders)[:depth]:
            x = torch.sigmoid(layer(x))
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Denoised normalised window(s) (..., 2W) from noisy normalised window(s) (..., 2W)."""
        return self.output(self.features(x))

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(weight (out, in), bias (out,)) float64 arrays of every layer, input to output (for numpy inference)."""
        return [
            (layer.weight.detach().double().numpy().copy(), layer.bias.detach().double().numpy().copy())
            for layer in (*self.encoders, self.output)
        ]


def numpy_forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """The SDAE forward pass in numpy: sigmoid on every layer but the last (same numbers as the torch model)."""
    for w, b in layers[:-1]:
        x = 1.0 / (1.0 + np.exp(-(x @ w.T + b)))
    w, b = layers[-1]
    return x @ w.T + b


# ---------------------------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainingConfig:
    """Settings of :func:`train_sdae` (defaults: the paper's Table 1 and Sec. 3.1.1).

    Attributes:
        optimizer: ``"adam"`` (Table 1) or ``"sgd"`` (SGD with momentum, the paper's SGDM of Fig. 10).
        adam_lr: Adam step size alpha (Table 1: 0.02).
        sgd_lr: SGD learning rate.
        sgd_momentum: SGD momentum coefficient.
        epochs: fine-tuning epochs of the stacked network (Table 1: 100).
        pretrain_epochs: epochs of layer-wise pre-training per DAE (stacks of two or more layers only).
        batch_size: windows per gradient step (Table 1: 100).
        n_samples: training windows (Sec. 3.1.1: 5000).
        hidden: widths of the sigmoid hidden layers (Sec. 3.1.1: (20, 20); DAE baseline: (20,)).
        window: positions per window W [samples].
        seed: seed of every random draw (data, initial weights, batches, GA).
        init: initial weights, ``"random"`` (Glorot uniform) or ``"ga"`` (genetic algorithm, Fig. 7).
        ga_population: GA population size.
        ga_generations: GA generations.
        ga_eval_samples: windows on which the GA evaluates the fitness (pre-training loss).
        validation_samples: held-out windows for the per-epoch validation loss and the final report.
        calibration_samples: held-out white-noise windows per sigma of the residual calibration.
        resample_noise: draw fresh noise on the same clean windows every epoch (Vincent et al.'s stochastic
            corruption); ``False`` keeps one fixed noisy copy (the paper's fixed data set).
        loss_weighting: ``"none"`` (eq. 19, plain MSE) or ``"inverse-variance"`` (each window's squared error
            divided by its sigma^2, so small noise levels count as much as large ones).
        data: how the training windows are made.
    """

    optimizer: str = "adam"
    adam_lr: float = 0.02
    sgd_lr: float = 0.1
    sgd_momentum: float = 0.9
    epochs: int = 100
    pretrain_epochs: int = 20
    batch_size: int = 100
    n_samples: int = 5000
    hidden: tuple[int, ...] = (20, 20)
    window: int = 10
    seed: int = 2022
    init: str = "random"
    ga_population: int = 16
    ga_generations: int = 10
    ga_eval_samples: int = 1000
    validation_samples: int = 1000
    calibration_samples: int = 1000
    resample_noise: bool = True
    loss_weighting: str = "inverse-variance"
    data: TrainingDataConfig = field(default_factory=TrainingDataConfig)

    def __post_init__(self):
        """Validate the fields (a bad value raises ``ValueError`` naming it)."""
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer must be 'adam' or 'sgd', got {self.optimizer!r}")
        if self.loss_weighting not in ("none", "inverse-variance"):
            raise ValueError(f"loss_weighting must be 'none' or 'inverse-variance', got {self.loss_weighting!r}")
        if self.init not in ("random", "ga"):
            raise ValueError(f"init must be 'random' or 'ga', got {self.init!r}")
        positive = ("epochs", "batch_size", "n_samples", "window", "ga_population", "validation_samples")
        for name in (*positive, "calibration_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.pretrain_epochs < 0 or self.ga_generations < 0:
            raise ValueError("pretrain_epochs and ga_generations must be >= 0")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must list at least one positive width, got {self.hidden}")

    @property
    def learning_rate(self) -> float:
        """Learning rate of the chosen optimizer."""
        return self.adam_lr if self.optimizer == "adam" else self.sgd_lr


def config_to_dict(config: TrainingConfig) -> dict:
    """Plain nested dict of a config (tuples as lists) for a checkpoint."""

    def plain(value):
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def config_from_dict(values: dict) -> TrainingConfig:
    """Rebuild a :class:`TrainingConfig` from :func:`config_to_dict` output (lists back to tuples)."""

    def tupled(value):
        return tuple(tupled(v) for v in value) if isinstance(value, list) else value

    data_values = {k: tupled(v) for k, v in dict(values.get("data", {})).items()}
    top = {k: tupled(v) for k, v in values.items() if k != "data"}
    return TrainingConfig(**top, data=TrainingDataConfig(**data_values))


# ---------------------------------------------------------------------------------------------------------------
# Genetic algorithm over initial weights (Fig. 7)
# ---------------------------------------------------------------------------------------------------------------


def _get_vector(module: nn.Module) -> np.ndarray:
    """All parameters of ``module`` as one float64 vector."""
    return torch.nn.utils.parameters_to_vector(module.parameters()).detach().double().numpy().copy()


def _set_vector(module: nn.Module, vector: np.ndarray) -> None:
    """Write a float vector into the parameters of ``module``."""
    with torch.no_grad():
        torch.nn.utils.vector_to_parameters(torch.as_tensor(vector, dtype=torch.float32), module.parameters())


def genetic_initial_weights(
    module: nn.Module,
    fitness_loss,
    rng: np.random.Generator,
    population: int = 16,
    generations: int = 10,
) -> list[float]:
    """Evolve the parameter vector of ``module`` to minimise ``fitness_loss(module)``; write the best into it.

    The first individual is the module's current (Glorot) vector, the others are Glorot-like draws with the
    same per-parameter spread. Each generation keeps the two best (elitism) and fills the rest with children of
    tournament-selected parents (size 3): blend crossover c = u p1 + (1 - u) p2 (u ~ U(0, 1) per gene), then
    Gaussian mutation of 10 % of the genes with 0.3x the initial spread. Returns the best loss per generation.
    """
    base = _get_vector(module)
    spread = np.full_like(base, max(float(np.std(base)), 1e-3))
    pop = base + spread * rng.uniform(-np.sqrt(3), np.sqrt(3), size=(population, base.size))
    pop[0] = base

    def evaluate(vectors: np.ndarray) -> np.ndarray:
        losses = np.empty(len(vectors))
        with torch.no_grad():
            for i, v in enumerate(vectors):
                _set_vector(module, v)
                losses[i] = float(fitness_loss(module))
        return losses

    losses = evaluate(pop)
    best_per_generation = [float(losses.min())]
    n_elite = min(2, population)
    for _ in range(generations):
        order = np.argsort(losses, kind="stable")
        children = [pop[i] for i in order[:n_elite]]
        while len(children) < population:
            p1, p2 = (pop[min(rng.integers(0, population, size=3), key=lambda j: losses[j])] for _ in range(2))
            u = rng.uniform(0.0, 1.0, size=base.size)
            child = u * p1 + (1.0 - u) * p2
            mutate = rng.uniform(size=base.size) < 0.1
            child = child + mutate * rng.normal(0.0, 0.3, size=base.size) * spread
            children.append(child)
        pop = np.asarray(children)
        losses = np.concatenate([losses[order[:n_elite]], evaluate(pop[n_elite:])])
        best_per_generation.append(float(losses.min()))
    _set_vector(module, pop[int(np.argmin(losses))])
    return best_per_generation


# ---------------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------------


def _optimizer(params, config: TrainingConfig) -> torch.optim.Optimizer:
    """The optimizer named by ``config`` over ``params``."""
    if config.optimizer == "adam":
        return torch.optim.Adam(params, lr=config.adam_lr)
    return torch.optim.SGD(params, lr=config.sgd_lr, momentum=config.sgd_momentum)


Batches = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def _fit(
    module: nn.Module,
    epoch_data,
    epochs: int,
    config: TrainingConfig,
    generator: torch.Generator,
    bar,
    validation: Batches | None = None,
) -> tuple[list[float], list[float]]:
    """Minibatch weighted-MSE training of ``module``; ``epoch_data()`` gives (x, y, weight) for each epoch.

    Returns the (train loss, validation loss) per epoch.
    """
    opt = _optimizer(module.parameters(), config)
    train_hist, val_hist = [], []
    for _ in range(epochs):
        x, y, w = epoch_data()
        n = x.shape[0]
        perm = torch.randperm(n, generator=generator)
        total = 0.0
        for start in range(0, n, config.batch_size):
            idx = perm[start : start + config.batch_size]
            opt.zero_grad()
            loss = _weighted_mse(module(x[idx]), y[idx], w[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        train_hist.append(total / n)
        if validation is not None:
            with torch.no_grad():
                val_hist.append(float(_weighted_mse(module(validation[0]), validation[1], validation[2])))
        bar.update(1)
        bar.set_postfix(loss=f"{train_hist[-1]:.2e}")
    return train_hist, val_hist


def _weighted_mse(out: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean over windows of weight * mean squared error of the window (eq. 18-19 when every weight is 1)."""
    return torch.mean(weight * torch.mean((out - target) ** 2, dim=1))


def _ga_init(module: nn.Module, batches: Batches, config: TrainingConfig, rng) -> list[float]:
    """Run the GA over ``module``'s initial weights with its (weighted) MSE on a subset as the fitness."""
    n = min(config.ga_eval_samples, batches[0].shape[0])
    x, y, w = (t[:n] for t in batches)
    return genetic_initial_weights(
        module, lambda m: _weighted_mse(m(x), y, w), rng, config.ga_population, config.ga_generations
    )


def _least_squares_output(model: StackedDenoisingAutoencoder, x: torch.Tensor, y: torch.Tensor) -> None:
    """Set the linear output layer to the ridge least-squares map from the top features of x to y."""
    with torch.no_grad():
        h = model.features(x).double()
        a = torch.cat([h, torch.ones(h.shape[0], 1, dtype=h.dtype)], dim=1)
        gram = a.T @ a + 1e-6 * h.shape[0] * torch.eye(a.shape[1], dtype=h.dtype)
        coef = torch.linalg.solve(gram, a.T @ y.double())
        model.output.weight.copy_(coef[:-1].T.float())
        model.output.bias.copy_(coef[-1].float())


class _EpochData:
    """Training batches for one epoch: fresh noise on the clean windows (or one fixed noisy copy), weighted."""

    def __init__(self, clean: CleanWindows, norm: Normalisation, config: TrainingConfig, rng: np.random.Generator):
        self.clean, self.norm, self.rng = clean, norm, rng
        self.resample = config.resample_noise
        if config.loss_weighting == "inverse-variance":
            inv = 1.0 / clean.sigma_m[clean.traj_idx] ** 2
            self.weight = torch.as_tensor(inv / inv.mean(), dtype=torch.float32)
        else:
            self.weight = torch.ones(len(clean.traj_idx))
        self.fixed = self._draw()

    def _draw(self) -> Batches:
        data = self.clean.draw(self.rng, self.norm)
        return torch.from_numpy(data.noisy), torch.from_numpy(data.clean), self.weight

    def __call__(self) -> Batches:
        """(noisy, clean, weight) tensors of this epoch."""
        return self._draw() if self.resample else self.fixed


def _pretrain(model, epoch_data: _EpochData, config, generator, rng, bar) -> tuple[list, list]:
    """Layer-wise pre-training of the encoders of ``model``, then the least-squares output layer."""
    pre_hist, ga_hist = [], []
    for k, width in enumerate(model.hidden):

        def stage(k=k) -> Batches:
            x, y, w = epoch_data()
            with torch.no_grad():
                return model.features(x, depth=k), (y if k == 0 else model.features(y, depth=k)), w

        first = stage()
        dae = DenoisingAutoencoder(
            first[0].shape[1], width, first[1].shape[1], "linear" if k == 0 else "sigmoid", generator
        )
        if config.init == "ga":
            ga_hist.append(_ga_init(dae, first, config, rng))
        pre_hist.append(_fit(dae, stage, config.pretrain_epochs, config, generator, bar)[0])
        with torch.no_grad():
            model.encoders[k].weight.copy_(dae.encoder.weight)
            model.encoders[k].bias.copy_(dae.encoder.bias)
    x, y, _ = epoch_data.fixed
    _least_squares_output(model, x, y)
    return pre_hist, ga_hist


def _mse_ratio(model: StackedDenoisingAutoencoder, x: np.ndarray, y: np.ndarray) -> float:
    """MSE(output, clean) / MSE(input, clean) on normalised windows (< 1 means the net removes noise)."""
    with torch.no_grad():
        out = model(torch.from_numpy(x)).numpy()
    return float(np.mean((out - y) ** 2) / np.mean((x - y) ** 2))


def train_sdae(config: TrainingConfig = TrainingConfig(), progress: bool = True):  # noqa: B008
    """Train an SDAE (or, with one hidden layer, a DAE) as configured; returns ``(model, history)``.

    The model carries its input ``normalisation`` and its white-noise residual ``calibration`` (see
    :func:`calibrate_noise`) as attributes. ``history`` holds per-epoch losses (``pretrain_loss`` per layer,
    ``train_loss``, ``val_loss``, ``ga_best_loss``), ``heldout_mse_ratio`` per noise kind and ``train_seconds``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    clean = make_clean_windows(config.n_samples, config.window, config.data, rng)
    norm = clean.fit_normalisation(config.data, rng)
    epoch_data = _EpochData(clean, norm, config, rng)
    val_clean = make_clean_windows(config.validation_samples, config.window, config.data, rng)
    val = _EpochData(val_clean, norm, config, rng).fixed
    model = StackedDenoisingAutoencoder(2 * config.window, config.hidden, generator)
    stacked = len(config.hidden) > 1
    total_epochs = config.epochs + (config.pretrain_epochs * len(config.hidden) if stacked else 0)
    history: dict = {"pretrain_loss": [], "ga_best_loss": []}
    with tqdm(total=total_epochs, desc=f"train {'SDAE' if stacked else 'DAE'}", disable=not progress) as bar:
        if stacked:
            history["pretrain_loss"], history["ga_best_loss"] = _pretrain(
                model, epoch_data, config, generator, rng, bar
            )
        elif config.init == "ga":
            history["ga_best_loss"] = [_ga_init(model, epoch_data.fixed, config, rng)]
        history["train_loss"], history["val_loss"] = _fit(model, epoch_data, config.epochs, config, generator, bar, val)
    model.eval()
    model.normalisation = norm
    model.calibration = calibrate_noise(
        model, norm, config.window, config.data, rng, n_windows=config.calibration_samples
    )
    held_out = val_clean.draw(rng, norm)
    history["heldout_mse_ratio"] = {
        str(kind): _mse_ratio(model, held_out.noisy[held_out.kind == kind], held_out.clean[held_out.kind == kind])
        for kind in config.data.noise_kinds
        if np.any(held_out.kind == kind)
    }
    history["train_seconds"] = time.perf_counter() - t0
    return model, history


# ---------------------------------------------------------------------------------------------------------------
# Residual calibration (used by the improved R estimator)
# ---------------------------------------------------------------------------------------------------------------


def calibrate_noise(
    model: StackedDenoisingAutoencoder,
    normalisation: Normalisation,
    window: int,
    data_config: TrainingDataConfig,
    rng: np.random.Generator,
    sigmas_m: tuple[float, ...] = CALIBRATION_SIGMAS_M,
    n_windows: int = 1000,
) -> NoiseCalibration:
    """Measure the net's white-noise residual curve E[d^2](sigma) on fresh held-out windows."""
    mean_sq, newest_sq = [], []
    for sigma in sigmas_m:
        data = fixed_noise_windows(n_windows, window, sigma, "white", data_config, rng, normalisation)
        with torch.no_grad():
            out = model(torch.from_numpy(data.noisy)).numpy().astype(float)
        d = ((out - data.noisy) * normalisation.scale_m).reshape(n_windows, window, 2)
        mean_sq.append(float(np.mean(d**2)))
        newest_sq.append(float(np.mean(d[:, -1] ** 2)))
    return NoiseCalibration(tuple(float(s) for s in sigmas_m), tuple(mean_sq), tuple(newest_sq))


# ---------------------------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------------------------


def project_version() -> str:
    """Installed version of the ``sdaenav`` distribution (``"unknown"`` when it is not installed)."""
    try:
        return metadata.version("sdaenav")
    except metadata.PackageNotFoundError:
        return "unknown"


def save_checkpoint(
    path: str | Path,
    model: StackedDenoisingAutoencoder,
    config: TrainingConfig,
    normalisation: Normalisation | None = None,
    history: dict | None = None,
    calibration: NoiseCalibration | None = None,
) -> Path:
    """Write weights, normalisation, calibration, config, architecture and versions (safetensors + JSON).

    ``normalisation`` and ``calibration`` default to the model's attributes (set by :func:`train_sdae`).
    """
    norm = normalisation if normalisation is not None else getattr(model, "normalisation", None)
    if norm is None:
        raise ValueError("save_checkpoint needs the input normalisation (none given and the model has none)")
    calib = calibration if calibration is not None else getattr(model, "calibration", None)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "project_version": project_version(),
        "architecture": {
            "n_inputs": model.n_inputs,
            "hidden": list(model.hidden),
            "hidden_activation": "sigmoid",
            "output_activation": "linear",
        },
        "state_dict": {k: v.detach().cpu().numpy().copy() for k, v in model.state_dict().items()},
        "normalisation": dataclasses.asdict(norm),
        "calibration": None if calib is None else {k: list(v) for k, v in dataclasses.asdict(calib).items()},
        "config": config_to_dict(config),
        "history": _plain(history or {}),
    }
    return write_payload(payload, path)


def _plain(value):
    """``value`` with numpy scalars and arrays turned into Python numbers and lists (for JSON)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass(frozen=True)
class SdaeCheckpoint:
    """What :func:`load_checkpoint` returns.

    Attributes:
        model: the network, in eval mode, with ``normalisation`` and ``calibration`` attributes set.
        config: the training configuration.
        normalisation: input normalisation the network expects.
        calibration: white-noise residual curve, or ``None`` if the checkpoint has none.
        history: training history (losses, held-out ratios, time).
        project_version: sdaenav version that wrote the file.
        path: the file read.
    """

    model: StackedDenoisingAutoencoder
    config: TrainingConfig
    normalisation: Normalisation
    calibration: NoiseCalibration | None
    history: dict
    project_version: str
    path: Path


def load_checkpoint(path: str | Path) -> SdaeCheckpoint:
    """Read and validate a checkpoint into a torch model; every problem raises a one-line :class:`CheckpointError`.

    Running the network does not need this (nor torch): :func:`estimation.sdae_checkpoint.read_inference_checkpoint`.
    """
    path = Path(path)
    payload = read_payload(path)
    checked_layers(path, payload)  # names, shapes, finite, not all zero
    arch = payload["architecture"]
    model = StackedDenoisingAutoencoder(int(arch["n_inputs"]), tuple(int(h) for h in arch["hidden"]))
    model.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in payload["state_dict"].items()})
    model.eval()
    norm, calib = normalisation_and_calibration(path, payload)
    try:
        config = config_from_dict(payload["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: invalid settings ({exc})") from None
    if 2 * config.window != model.n_inputs:
        raise CheckpointError(
            f"checkpoint {path}: window {config.window} does not match the {model.n_inputs} network inputs"
        )
    model.normalisation = norm
    model.calibration = calib
    return SdaeCheckpoint(
        model, config, norm, calib, dict(payload.get("history", {})), str(payload.get("project_version")), path
    )


def checkpoint_kind(ckpt: SdaeCheckpoint) -> str:
    """What a checkpoint holds: ``"dae"`` (one hidden layer), ``"sdae-sgd"`` (stacked, SGD) or ``"sdae"``."""
    return kind_of(ckpt.model.hidden, ckpt.config.optimizer)


def load_checkpoint_for(path: str | Path, estimator: str) -> InferenceCheckpoint:
    """The checkpoint's network for ``estimator``: refused if it is of another kind (read without torch)."""
    return read_inference_checkpoint(path, estimator)


def convert_legacy_checkpoint(old: str | Path, new: str | Path) -> Path:
    """Rewrite a format-1 checkpoint (a torch pickle, ``.pt``) in the current format (safetensors + JSON)."""
    old = Path(old)
    try:
        payload = torch.load(old, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not a checkpoint"
        raise CheckpointError(f"checkpoint {old}: not a format-1 sdaenav checkpoint ({type(exc).__name__})") from None
    legacy = isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT
    if not legacy or payload.get("format_version") != 1:
        raise CheckpointError(f"checkpoint {old}: not a format-1 sdaenav checkpoint")
    payload["state_dict"] = {k: v.detach().cpu().numpy().copy() for k, v in payload["state_dict"].items()}
    payload["format_version"] = CHECKPOINT_FORMAT_VERSION
    payload["history"] = _plain(payload.get("history", {}))
    written = write_payload(payload, new)
    load_checkpoint(written)  # the converted file reads back
    return written


def default_training_configs(period_s: float = REFERENCE_PERIOD_S) -> dict[str, TrainingConfig]:
    """The configuration of every shipped checkpoint trained at ``period_s`` [s]: SDAE (Adam), DAE, SDAE (SGD).

    At every period the motions are the same physical ones (speeds in m/s, turn rates and their correlation times
    in seconds), sampled every ``period_s``; no ETH/UCY track goes into a shipped network, so every benchmark cell
    on them is unseen data. At 0.1 s these are the paper's settings (Table 1). Away from it a window spans more
    motion and Table 1's budget leaves a larger motion residual (3.9 cm at 0.4 s, against 1 cm at 0.1 s), so those
    networks train on twice the windows for three times the epochs (2.2 cm at 0.4 s; 25-45 s per network), and SGD
    at a third of the step (at 0.1 it stalls there, with a 14 cm residual). Chosen at 0.4 s on the odd ETH/UCY
    tracks of the ``eth-ucy-0.4`` benchmark cell (selection; the even ones are the report) and used unchanged at
    every other period off 0.1 s (0.14-0.8 s).
    """
    data = TrainingDataConfig(dt_s=period_s)
    return {
        "sdae": TrainingConfig(data=data, **period_budget(period_s, "adam")),
        "dae": TrainingConfig(hidden=(20,), data=data, **period_budget(period_s, "adam")),
        "sdae-sgd": TrainingConfig(optimizer="sgd", data=data, **period_budget(period_s, "sgd")),
    }


def period_budget(period_s: float, optimizer: str) -> dict[str, float]:
    """The training budget of the shipped networks at ``period_s`` beyond :class:`TrainingConfig`'s defaults.

    Table 1's at 0.1 s (nothing changed); at any other period twice the windows for three times the epochs, and
    for SGD a third of the step (:func:`default_training_configs` says why). ``sdaenav train --period`` starts
    from it too.
    """
    if period_s == REFERENCE_PERIOD_S:
        return {}
    budget: dict[str, float] = {"epochs": 300, "n_samples": 10_000}
    if optimizer == "sgd":
        budget["sgd_lr"] = 0.03
    return budget


def train_default_checkpoints(
    out_dir: str | Path = CHECKPOINT_DIR, progress: bool = True, periods_s: tuple[float, ...] | None = None
) -> dict[tuple[str, float], Path]:
    """Train the shipped checkpoints (deterministic seeds) into ``out_dir``; returns (kind, period) -> written path.

    ``periods_s`` picks the sample periods (default: every period of ``PERIOD_CHECKPOINT_FILES``). Each network
    takes 5-15 s on one CPU thread; with ``torch.set_num_threads(1)`` the weights are the same on every run.
    """
    out = Path(out_dir)
    written = {}
    for period in periods_s or sorted({p for files in PERIOD_CHECKPOINT_FILES.values() for p in files}):
        for kind, config in default_training_configs(period).items():
            model, history = train_sdae(config, progress=progress)
            name = PERIOD_CHECKPOINT_FILES[kind][period]
            written[kind, period] = save_checkpoint(out / name, model, config, history=history)
    return written
