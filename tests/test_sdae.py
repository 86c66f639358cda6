"""SDAE/DAE: training data, denoising, deterministic training, checkpoints, SDAE-driven R estimators."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from estimation.r_base import RContext
from estimation.sdae import (
    CHECKPOINT_FORMAT_VERSION,
    CheckpointError,
    TrainingConfig,
    default_checkpoint_path,
    load_checkpoint,
    numpy_forward,
    save_checkpoint,
    train_sdae,
)
from estimation.sdae_checkpoint import read_inference_checkpoint, read_payload, write_payload
from estimation.sdae_r import SDAE_R_ESTIMATORS, PaperSdaeR, SdaeR, load_denoiser
from estimation.training_data import (
    MOTION_MODELS,
    Normalisation,
    TrainingDataConfig,
    clean_trajectories,
    eth_ucy_frame_period_s,
    fixed_noise_windows,
    make_training_windows,
    normalise_windows,
    read_eth_ucy,
)

torch.set_num_threads(1)

TINY = TrainingConfig(
    epochs=3,
    pretrain_epochs=2,
    n_samples=300,
    validation_samples=100,
    calibration_samples=50,
    ga_population=4,
    ga_generations=2,
    ga_eval_samples=100,
    seed=7,
)


@pytest.fixture(scope="module")
def tiny_trained():
    return train_sdae(TINY, progress=False)


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(default_checkpoint_path("sdae"))


# --- training data -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MOTION_MODELS)
def test_motion_models_stay_within_the_speed_range(model):
    traj = clean_trajectories(model, 20, 40, np.random.default_rng(0))
    speed = np.linalg.norm(np.diff(traj, axis=1), axis=-1) / 0.1
    assert traj.shape == (20, 40, 2)
    assert speed.max() <= 1.5 + 1e-9
    if model != "stop-and-go":
        assert speed.min() >= 0.2 - 1e-9


def test_windows_are_float32_labelled_and_translation_invariant():
    data = make_training_windows(200, 10, TrainingDataConfig(), np.random.default_rng(1))
    assert data.noisy.shape == data.clean.shape == (200, 20)
    assert data.noisy.dtype == np.float32 and data.sigma_m.shape == data.kind.shape == (200,)
    assert set(data.kind) <= {"white", "pink", "brown", "blue"}
    assert np.all((data.sigma_m >= 0.01) & (data.sigma_m <= 0.5))
    noisy = np.random.default_rng(2).normal(size=(3, 10, 2))
    norm = Normalisation("mean", 0.3)
    a, _ = normalise_windows(noisy, None, norm)
    b, _ = normalise_windows(noisy + np.array([5.0, -2.0]), None, norm)
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("center", ["line", "quadratic"])
def test_a_polynomial_centring_makes_every_constant_velocity_the_same_input(center):
    noisy = np.random.default_rng(2).normal(size=(3, 10, 2))
    k = np.arange(10)[:, None]
    trend = k * np.array([0.35, -0.2])  # 3.5 and 2 m/s at 0.1 s
    norm = Normalisation(center, 0.3)
    a, _ = normalise_windows(noisy, None, norm)
    b, _ = normalise_windows(noisy + trend + np.array([5.0, -2.0]), None, norm)
    np.testing.assert_allclose(a, b, atol=1e-5)
    line, _ = normalise_windows(trend[None], None, norm)
    np.testing.assert_allclose(line, 0.0, atol=1e-6)  # a straight line is all offset
    bend, _ = normalise_windows((trend + 0.01 * k**2 * np.array([1.0, 0.5]))[None], None, norm)  # 2 m/s^2
    assert (np.abs(bend).max() < 1e-6) == (center == "quadratic")  # a parabola only for the quadratic one


def test_the_shipped_networks_take_out_a_parabola_and_a_bad_centring_is_refused():
    assert TrainingDataConfig().center == "quadratic"
    assert load_denoiser().normalisation.center == "quadratic"
    with pytest.raises(ValueError, match="center must be one of"):
        TrainingDataConfig(center="median")


def test_eth_ucy_reader(tmp_path):
    path = tmp_path / "biwi_eth.txt"
    path.write_text("10\t1\t0.0\t1.0\n0\t1\t0.5\t0.5\n0\t2\t3.0\t3.0\n")
    tracks = read_eth_ucy(path)
    assert eth_ucy_frame_period_s(path) == pytest.approx(0.667)
    assert eth_ucy_frame_period_s(tmp_path / "students001.txt") == pytest.approx(0.4)
    times, xy = tracks[1]
    np.testing.assert_allclose(times, [0.0, 0.667])
    np.testing.assert_allclose(xy, [[0.5, 0.5], [0.0, 1.0]])


# --- denoising quality (shipped checkpoint) --------------------------------------------------------------------


@pytest.mark.parametrize("kind, bound", [("white", 0.5), ("pink", 0.8), ("brown", 1.0), ("blue", 0.5)])
def test_shipped_sdae_lowers_the_error_of_held_out_noisy_windows(shipped, kind, bound):
    rng = np.random.default_rng(12345)  # not the training seed
    ratios = []
    for sigma in (0.03, 0.1, 0.3):
        data = fixed_noise_windows(
            400, shipped.config.window, sigma, kind, shipped.config.data, rng, shipped.normalisation
        )
        with torch.no_grad():
            out = shipped.model(torch.from_numpy(data.noisy)).numpy()
        ratios.append(np.mean((out - data.clean) ** 2) / np.mean((data.noisy - data.clean) ** 2))
    assert max(ratios) < bound, ratios


def test_numpy_inference_matches_torch(shipped):
    window = np.cumsum(np.random.default_rng(3).normal(0.05, 0.1, size=(10, 2)), axis=0) + 4.0
    norm = shipped.normalisation
    x = ((window - norm.offsets(window)) / norm.scale_m).ravel()
    with torch.no_grad():
        ref = shipped.model(torch.from_numpy(x.astype(np.float32))).numpy()
    np.testing.assert_allclose(numpy_forward(shipped.model.numpy_layers(), x), ref, atol=1e-5)
    residual = (ref - x).reshape(10, 2) * norm.scale_m
    np.testing.assert_allclose(load_denoiser().residual(window), residual, atol=1e-6)


# --- training ----------------------------------------------------------------------------------------------------


def test_training_is_deterministic_for_a_seed(tiny_trained):
    model, history = tiny_trained
    again, history_again = train_sdae(TINY, progress=False)
    for (name, a), b in zip(model.state_dict().items(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert history["train_loss"] == history_again["train_loss"]
    other, _ = train_sdae(dataclasses.replace(TINY, seed=8), progress=False)
    assert not torch.equal(model.output.weight, other.output.weight)
    assert len(history["pretrain_loss"]) == 2 and len(history["train_loss"]) == 3


def test_ga_initialisation_runs_on_a_tiny_config():
    model, history = train_sdae(dataclasses.replace(TINY, init="ga"), progress=False)
    assert len(history["ga_best_loss"]) == 2  # one GA per pre-trained layer
    for best in history["ga_best_loss"]:
        assert len(best) == TINY.ga_generations + 1
        assert all(b2 <= b1 for b1, b2 in zip(best, best[1:], strict=False))  # elitism: never worse
    assert np.isfinite(history["train_loss"][-1])


# --- checkpoints -------------------------------------------------------------------------------------------------


def test_checkpoint_round_trip(tiny_trained, tmp_path):
    model, history = tiny_trained
    path = save_checkpoint(tmp_path / "m.pt", model, TINY, history=history)
    loaded = load_checkpoint(path)
    assert loaded.config == TINY
    assert loaded.normalisation == model.normalisation
    assert loaded.calibration == model.calibration
    assert loaded.history["train_loss"] == history["train_loss"]
    x = torch.randn(5, 20, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(loaded.model(x), model(x))


def _payload(tiny_trained, tmp_path):
    model, history = tiny_trained
    return read_payload(save_checkpoint(tmp_path / "ok.safetensors", model, TINY, history=history))


def _corrupt(kind, payload, path):
    if kind == "garbage":
        path.write_bytes(b"not a checkpoint file at all")
        return
    if kind == "legacy":
        torch.save({"format": "sdaenav-sdae-checkpoint", "format_version": 1}, path)
        return
    if kind == "no-marker":
        payload = {"state_dict": payload["state_dict"]}
    elif kind == "version":
        payload["format_version"] = CHECKPOINT_FORMAT_VERSION + 1
    elif kind == "shape":
        payload["state_dict"]["encoders.1.weight"] = np.zeros((20, 7), dtype=np.float32)
    write_payload(payload, path)


@pytest.mark.parametrize(
    "kind, message",
    [
        ("missing", "file not found"),
        ("garbage", "not an sdaenav SDAE checkpoint"),
        ("legacy", "a format-1 torch checkpoint; convert it with estimation.sdae.convert_legacy_checkpoint"),
        ("no-marker", "not an sdaenav SDAE checkpoint"),
        ("version", f"format version {CHECKPOINT_FORMAT_VERSION + 1}, this sdaenav reads version"),
        ("shape", "weight 'encoders.1.weight' has shape (20, 7), the architecture expects (20, 20)"),
    ],
)
def test_checkpoint_errors_have_clear_one_line_messages(tiny_trained, tmp_path, kind, message):
    path = tmp_path / "bad.pt"
    if kind != "missing":
        _corrupt(kind, _payload(tiny_trained, tmp_path), path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    assert message in str(err.value)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_default_checkpoints_exist_and_unknown_kind_is_refused():
    for kind in ("sdae", "dae", "sdae-sgd"):
        ckpt = load_checkpoint(default_checkpoint_path(kind))
        assert ckpt.calibration is not None
        assert ckpt.path.stat().st_size < 50_000
    assert load_checkpoint(default_checkpoint_path("dae")).model.hidden == (20,)
    with pytest.raises(ValueError, match="unknown checkpoint kind"):
        default_checkpoint_path("lstm")


# --- R estimators ------------------------------------------------------------------------------------------------


def _ctx(z, nominal=0.1):
    return RContext(
        t_s=0.0, z=np.asarray(z, float), z_pred=np.asarray(z, float), hph=np.eye(2) * 0.01, nominal_sigma_m=nominal
    )


def test_sdae_paper_is_eq_15_on_a_hand_made_window(shipped):
    window = np.array([[0.1 * k, 0.05 * k] for k in range(10)]) + np.array(
        [[0.02, -0.01], [-0.03, 0.02], [0.01, 0.0], [0.0, 0.03], [-0.02, -0.02]] * 2
    )
    est = PaperSdaeR()
    for z in window[:-1]:
        np.testing.assert_allclose(est.estimate(_ctx(z, nominal=0.2)), 0.04 * np.eye(2))
    r = est.estimate(_ctx(window[-1]))
    norm = shipped.normalisation
    x = ((window - norm.offsets(window)) / norm.scale_m).ravel().astype(np.float32)
    with torch.no_grad():
        s_nf = shipped.model(torch.from_numpy(x)).numpy().reshape(10, 2) * norm.scale_m + norm.offsets(window)
    d = s_nf[-1] - window[-1]
    np.testing.assert_allclose(r, np.diag(d**2), rtol=1e-4, atol=1e-9)
    est.reset()
    np.testing.assert_allclose(est.estimate(_ctx(window[-1], nominal=0.2)), 0.04 * np.eye(2))


@pytest.mark.parametrize("sigma", [0.02, 0.1, 0.3])
def test_sdae_r_tracks_the_true_variance_on_white_noise(sigma):
    rng = np.random.default_rng(int(sigma * 1000))
    truth = clean_trajectories("constant-velocity", 1, 200, rng)[0]
    measured = truth + sigma * rng.standard_normal(truth.shape)
    est = SdaeR()
    rs = np.array([np.diag(est.estimate(_ctx(z, nominal=0.1))) for z in measured])
    ratio = np.median(rs[100:], axis=0) / sigma**2
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_sdae_r_precision_correction_is_nu_over_nu_minus_2_and_unbiases_the_precision():
    """One quadratic-centred window of 10 samples has nu = 7 (factor 1.4); the forgetting average at 0.9 has nu ~ 20.

    With the correction the mean of sigma^2 / R (the precision the filter uses) is about 1 on white noise, where the
    plain estimate's is ~1.1 (harmonic mean of R / sigma^2 ~0.90, which made the filter overconfident).
    """
    import math

    from estimation.sdae_r import _log_precision_corrections

    table = _log_precision_corrections(10, "quadratic", 0.9, 1)
    assert math.exp(table[0]) == pytest.approx(1.4)
    assert math.exp(table[-1]) == pytest.approx(1.111, abs=2e-3)
    assert math.exp(_log_precision_corrections(10, "quadratic", 0.9, 2)[-1]) == pytest.approx(1.0525, abs=2e-3)
    rng = np.random.default_rng(5)
    truth = clean_trajectories("constant-velocity", 1, 2000, rng)[0]
    sigma = 0.1
    measured = truth + sigma * rng.standard_normal(truth.shape)
    precision = {}
    for corrected in (False, True):
        est = SdaeR(precision_correction=corrected)
        rs = np.array([np.diag(est.estimate(_ctx(z, nominal=sigma))) for z in measured])[50:]
        precision[corrected] = float(np.mean(sigma**2 / rs))
    assert 1.05 < precision[False] < 1.2 and 0.93 < precision[True] < 1.05, precision
    with pytest.raises(ValueError, match="precision_correction must be true or false"):
        SdaeR(precision_correction="no")


def test_sdae_estimators_are_registered_positive_definite_and_share_one_model():
    assert {"sdae", "sdae-paper", "dae", "dae-paper", "sdae-sgd"} <= set(SDAE_R_ESTIMATORS)
    rng = np.random.default_rng(4)
    for name, factory in SDAE_R_ESTIMATORS.items():
        a, b = factory(), factory()
        assert a.name == name and a.denoiser is b.denoiser
        for z in rng.normal(size=(15, 2)):
            r = a.estimate(_ctx(z))
            assert r.shape == (2, 2) and np.allclose(r, r.T) and np.all(np.linalg.eigvalsh(r) > 0)
    with pytest.raises(ValueError, match="forgetting"):
        SdaeR(forgetting=1.0)


def test_running_a_network_never_imports_torch():
    """Inference reads the checkpoint with numpy: a fresh interpreter running the sdae estimator has no torch."""
    import subprocess
    import sys

    code = (
        "import sys; from estimation.registry import make_estimator; import numpy as np;"
        "from estimation.interfaces import EstimatorInput;"
        "est = make_estimator('sdae'); est.reset();"
        "[est.step(EstimatorInput(0.1 * k, np.array([[1.0 + 0.1 * k, 2.0]]), np.zeros(2), 0.02)) for k in range(15)];"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_inference_reader_and_the_torch_model_agree(tiny_trained, tmp_path):
    model, history = tiny_trained
    path = save_checkpoint(tmp_path / "m.safetensors", model, TINY, history=history)
    ckpt = read_inference_checkpoint(path, "sdae")
    for (w, b), (w2, b2) in zip(ckpt.layers, model.numpy_layers(), strict=True):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    assert ckpt.window == TINY.window and ckpt.hidden == tuple(TINY.hidden)
    with pytest.raises(CheckpointError, match="needs a checkpoint of kind dae"):
        read_inference_checkpoint(path, "dae")


def test_bench_sdae_r_prints_a_finite_ratio_per_estimator_and_nominal():
    """benchmarks/bench_sdae_r.py (the README's mean R / sigma^2 figures) runs on a small case."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_sdae_r.py"
    out = subprocess.run([sys.executable, str(script), "--seeds", "1", "--samples", "30"], capture_output=True,
                         text=True, timeout=120, check=True).stdout.splitlines()  # fmt: skip
    assert len(out) == 10 and "prior_weight 1)" in out[1] and out[5].startswith("mean sigma^2 / R")
    ratios = np.array([[float(v) for v in line.split()[-5:]] for line in out[1:5] + out[6:]])
    assert np.all(np.isfinite(ratios) & (ratios > 0))


@pytest.mark.parametrize(
    "argv,needle",
    [(["--seeds", "0"], "--seeds"), (["--samples", "5"], "--samples"), (["--prior-weight", "-1"], "--prior-weight")],
)
def test_bench_sdae_r_refuses_bad_input_in_one_line(argv, needle):
    """No seeds, too short a path or a negative prior weight is a usage error, not a table of NaN or a traceback."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_sdae_r.py"
    run = subprocess.run([sys.executable, str(script), *argv], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stdout == ""
    assert needle in run.stderr.strip().splitlines()[-1] and "Traceback" not in run.stderr


def test_the_sdae_measures_how_much_of_a_coloured_noise_it_sees():
    from estimation.r_estimators import make_r_estimator
    from estimation.sdae_r import _COLOUR_RATIOS

    _COLOUR_RATIOS.clear()  # other tests' estimators measured theirs
    est = SdaeR().batched()
    phis = np.array([-0.4, 0.0, 0.5, 0.8])
    ratios = est.colour_ratios(phis)
    assert ratios[1] == 1.0  # white noise is the reference
    assert np.all(np.diff(ratios) < 0.0)  # the trend taken out of each window takes more of a slower noise
    assert 1.05 < ratios[0] < 1.4 and 0.15 < ratios[3] < 0.4  # measured: 1.17 and 0.26 (README)
    table = next(iter(_COLOUR_RATIOS.values()))[1]
    np.testing.assert_array_equal(SdaeR().batched().colour_ratios(phis), ratios)
    assert len(_COLOUR_RATIOS) == 1 and next(iter(_COLOUR_RATIOS.values()))[1] is table  # once per process, settings
    SdaeR(forgetting=0.8).batched().colour_ratios(phis)
    assert len(_COLOUR_RATIOS) == 2
    members = np.repeat(phis, 3)  # members of one correlation share its ratio, in any order and number
    np.testing.assert_array_equal(SdaeR().batched().colour_ratios(members), np.repeat(ratios, 3))
    np.testing.assert_array_equal(SdaeR().batched().colour_ratios(phis[::-1]), ratios[::-1])
    assert len(_COLOUR_RATIOS) == 2
    _COLOUR_RATIOS.clear()
    np.testing.assert_array_equal(SdaeR().batched().colour_ratios(phis), ratios)  # seeded: the same every time
    fixed = make_r_estimator("fixed").batched()
    np.testing.assert_array_equal(fixed.colour_ratios(phis), np.ones(4))  # the nominal is the marginal variance


def test_the_shipped_networks_colour_ratios_are_stored_as_a_measure_gives_them():
    from estimation.registry import VARIANT_SETTINGS
    from estimation.sdae_r import (
        _COLOUR_RATIOS,
        DaeR,
        SgdSdaeR,
        _measure_colour_ratios,
        _store_key,
        _stored_colour_ratios,
        coloured_correlations,
    )

    phis = coloured_correlations(VARIANT_SETTINGS["sdae-bank"]["q_bank_noise_correlations"])
    for cls in (SdaeR, SgdSdaeR, DaeR):
        est = cls().batched()
        key = est.colour_ratio_key()
        name = _store_key(est.networks, key, phis)
        assert name in _stored_colour_ratios(), (
            f"{cls.__name__}: no stored colour ratios for the shipped checkpoint; run "
            "estimation.sdae_r.refresh_colour_ratio_store()"
        )
        measured = _measure_colour_ratios(est.networks, key, phis)
        np.testing.assert_array_equal(_stored_colour_ratios()[name], measured)  # to the bit: the same numbers
        _COLOUR_RATIOS.clear()
        np.testing.assert_array_equal(est.colour_ratios(np.array([0.0, *phis])), np.r_[1.0, measured])
    other = SdaeR(forgetting=0.8).batched()  # settings the store does not hold: measured
    assert _store_key(other.networks, other.colour_ratio_key(), phis) not in _stored_colour_ratios()
