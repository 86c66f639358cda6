"""The period-aware SDAE: one network per sample period, picked per track from its measurement times."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from estimation.r_base import BatchRContext, RContext
from estimation.sdae_checkpoint import (
    PERIOD_CHECKPOINT_FILES,
    REFERENCE_PERIOD_S,
    CheckpointError,
    default_checkpoint_path,
    default_checkpoint_paths,
    nearest_period,
    read_inference_checkpoint,
    read_payload,
)
from estimation.sdae_r import (
    SDAE_R_ESTIMATORS,
    PeriodNetworks,
    SdaeR,
    WindowDenoiser,
    load_denoiser,
    load_networks,
    window_period_s,
)
from estimation.training_data import Normalisation, clean_trajectories

SHIPPED_PERIODS_S = (0.1, 0.14, 0.2, 0.28, 0.4, 0.57, 0.8)  # a factor of about sqrt(2) apart


def _ctx(t_s: float, z: np.ndarray, nominal: float = 0.1) -> RContext:
    return RContext(t_s=t_s, z=np.asarray(z, float), z_pred=np.asarray(z, float), hph=np.eye(2) * 0.01,
                    nominal_sigma_m=nominal)  # fmt: skip


def _measured(dt_s: float, sigma_m: float, n: int, seed: int) -> np.ndarray:
    """A walker (unicycle motion at 0.2-1.5 m/s) sampled every dt_s with white noise of sigma_m."""
    rng = np.random.default_rng(seed)
    truth = clean_trajectories("unicycle", 1, n, rng, dt_s=dt_s)[0]
    return truth + sigma_m * rng.standard_normal(truth.shape)


# --- shipped networks ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(PERIOD_CHECKPOINT_FILES))
def test_every_kind_ships_a_network_per_period_trained_at_that_period(kind):
    from estimation.sdae import config_from_dict, default_training_configs

    paths = default_checkpoint_paths(kind)
    assert set(paths) == set(SHIPPED_PERIODS_S)
    assert paths[REFERENCE_PERIOD_S] == default_checkpoint_path(kind)
    for period, path in paths.items():
        ckpt = read_inference_checkpoint(path, kind)
        assert ckpt.sample_period_s == period and ckpt.window == 10 and ckpt.calibration is not None
        # the file is what the documented training command writes (same seed -> same weights, checked by hand)
        assert config_from_dict(read_payload(path)["config"]) == default_training_configs(period)[kind]


def test_the_nearest_period_rule():
    periods = (0.1, 0.4)
    assert [nearest_period(periods, p) for p in (0.02, 0.1, 0.19, 0.2, 0.21, 0.4, 0.667, 3.0)] == [
        0,
        0,
        0,
        0,
        1,
        1,
        1,
        1,
    ]
    assert nearest_period(periods, 0.0) == nearest_period(periods, np.nan) == 0  # times that do not advance: 0.1 s
    assert window_period_s(np.array([0.0, 0.4, 0.8, 1.6, 2.0, 2.4])) == pytest.approx(0.4)  # one missed detection


def test_a_track_picks_its_network_from_its_sample_period():
    networks = load_networks()
    assert networks.periods_s == SHIPPED_PERIODS_S and networks.reference is load_denoiser()
    for dt_s, expected in ((0.1, 0.1), (0.25, 0.28), (0.4, 0.4), (0.667, 0.57), (0.9, 0.8)):
        est = SdaeR()
        for k, z in enumerate(_measured(dt_s, 0.1, 12, 0)):
            est.estimate(_ctx(k * dt_s, z))
        assert est.denoiser.sample_period_s == expected
        est.reset()
        assert est.denoiser is networks.reference


@pytest.mark.parametrize(("sigma", "old_factor"), [(0.05, 2.0), (0.1, 1.25), (0.2, 1.0)])
def test_sdae_r_at_0p4_s_tracks_the_true_variance_where_the_0p1_s_network_does_not(sigma, old_factor):
    """The bug this fixes: at 0.4 s the 0.1 s network reads the motion as noise (R too large at low noise). Since
    the windows' least-squares parabola is taken out before the network, only what a parabola does not follow is
    left to misread (measured: 2.5x, 1.4x, 1.1x the period-aware R; 41x, 18x, 1.9x with mean-centred windows)."""
    measured = _measured(0.4, sigma, 200, int(sigma * 1000))
    aware, old = SdaeR(), SdaeR(default_checkpoint_path("sdae"))
    r_aware = np.array([np.diag(aware.estimate(_ctx(0.4 * k, z))) for k, z in enumerate(measured)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 0.4 s is 4x from the 0.1 s network: it says so (tested below)
        r_old = np.array([np.diag(old.estimate(_ctx(0.4 * k, z))) for k, z in enumerate(measured)])
    ratio_aware = np.median(r_aware[30:]) / sigma**2  # both axes pooled (measured 0.73-1.51 over 8 seeds)
    ratio_old = np.median(r_old[30:]) / sigma**2
    assert 0.5 < ratio_aware < 2.0, ratio_aware
    assert ratio_old > old_factor * ratio_aware, (ratio_old, ratio_aware)


@pytest.mark.parametrize(("dt_s", "coarse_s", "sigma"), [(0.2, 0.1, 0.05), (0.57, 0.4, 0.1), (0.8, 0.4, 0.1)])
def test_between_0p1_and_0p4_s_and_beyond_them_a_track_gets_an_r_near_the_truth(dt_s, coarse_s, sigma):
    """The bug this fixes: with networks at 0.1 and 0.4 s only, a track at 0.2 s took the 0.1 s network and one at
    0.57 or 0.8 s the 0.4 s one, whose R came out 1.6-5.4x (sigma 0.05 m), 1.6-2.6x and 5-16x (0.1 m) too large
    over 5 seeds (mean-centred windows). With the grid of networks: 1.1-1.3x, 0.9-1.3x and 0.7-1.6x on the same
    seeds. The networks that take out each window's parabola misread less at the wrong period (here the coarse
    network's R is 1.16x, 1.24x and 2.1x the period-aware one's), and the 0.8 s one is the least sure (0.96-1.7x
    over 8 unicycle walkers at 0.1 m; its training motions leave a 2.8 cm residual)."""
    measured = _measured(dt_s, sigma, 200, int(dt_s * 1000))
    aware, coarse = SdaeR(), SdaeR(default_checkpoint_paths("sdae")[coarse_s])
    r_aware = np.array([np.diag(aware.estimate(_ctx(dt_s * k, z))) for k, z in enumerate(measured)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 0.8 s is 2x from the 0.4 s network: it may say so
        r_coarse = np.array([np.diag(coarse.estimate(_ctx(dt_s * k, z))) for k, z in enumerate(measured)])
    assert aware.denoiser.sample_period_s == dt_s
    ratio_aware = np.median(r_aware[30:]) / sigma**2
    ratio_coarse = np.median(r_coarse[30:]) / sigma**2
    assert 0.6 < ratio_aware < 2.0, ratio_aware
    assert ratio_coarse > 1.1 * ratio_aware, (ratio_coarse, ratio_aware)


@pytest.mark.parametrize(("dt_s", "sigma"), [(0.1, 0.02), (0.1, 0.05), (0.4, 0.1)])
def test_r_does_not_grow_with_the_speed_of_a_straight_line(dt_s, sigma):
    """The bug this fixes: networks fed mean-centred windows read speed beyond their training range (1.5 m/s) as
    noise: on a straight line at 2 m/s the 0.1 s network's R was 2.8x the truth at 5 cm of noise and 12x at 2 cm,
    at 3 m/s 25x and 155x, the 0.4 s one's 14-156x at 10 cm from 2 to 3 m/s. With the window's least-squares
    parabola taken out before the network (``center = "quadratic"``) every constant velocity is the same input."""
    rng = np.random.default_rng(int(1000 * dt_s + 100 * sigma))
    noise, heading = sigma * rng.standard_normal((150, 2)), rng.uniform(0.0, 2.0 * np.pi)
    ratios = []
    for speed in (0.2, 1.5, 3.0, 6.0):  # the same noise on every line: only the speed differs
        truth = speed * dt_s * np.arange(150)[:, None] * np.array([np.cos(heading), np.sin(heading)])
        measured = truth + noise
        est = SdaeR()
        r = np.array([np.diag(est.estimate(_ctx(dt_s * k, z, nominal=sigma))) for k, z in enumerate(measured)])
        ratios.append(np.median(r[30:]) / sigma**2)
    assert est.denoiser.normalisation.center == "quadratic"
    assert max(ratios) < 1.02 * min(ratios) and 0.5 < min(ratios) and max(ratios) < 2.0, ratios


@pytest.mark.parametrize(("speed", "radius", "bound"), [(2.0, 1.0, 1.3), (3.0, 1.5, 1.5), (4.0, 2.0, 1.7)])
def test_r_stays_near_the_truth_on_circles_turned_harder_than_the_training_motions(speed, radius, bound):
    """The bug this fixes: a turn with more centripetal acceleration than the training motions (at most 2.25 m/s^2)
    was read as noise: on circles at 4, 6 and 8 m/s^2 with 5 cm of noise the mean-centred 0.1 s network's R was 4.1x,
    21x and 55x the truth. With the window's parabola taken out: 1.03x, 1.17x and 1.35x."""
    sigma, dt_s = 0.05, 0.1
    phase = speed / radius * dt_s * np.arange(200)
    truth = radius * np.column_stack([np.cos(phase), np.sin(phase)])
    measured = truth + sigma * np.random.default_rng(5).standard_normal(truth.shape)
    est = SdaeR()
    r = np.array([np.diag(est.estimate(_ctx(dt_s * k, z, nominal=sigma))) for k, z in enumerate(measured)])
    assert 0.7 < np.median(r[30:]) / sigma**2 < bound, np.median(r[30:]) / sigma**2


def test_the_0p1_s_path_is_the_single_0p1_s_network():
    """At 0.1 s the default estimator gives exactly what the 0.1 s checkpoint alone gives (the numbers of before)."""
    measured = _measured(0.1, 0.05, 60, 3)
    for name in ("sdae", "sdae-paper", "dae"):
        default, alone = (
            SDAE_R_ESTIMATORS[name](),
            SDAE_R_ESTIMATORS[name](default_checkpoint_path(SDAE_R_ESTIMATORS[name].default_kind)),
        )
        for k, z in enumerate(measured):
            np.testing.assert_array_equal(default.estimate(_ctx(0.1 * k, z)), alone.estimate(_ctx(0.1 * k, z)))


@pytest.mark.parametrize("name", ["sdae", "sdae-paper"])
def test_batched_twin_serves_tracks_of_different_periods_in_one_call(name):
    """Tracks 0 and 2 at 0.1 s, track 1 at 0.4 s, updated together: the same R as three per-track estimators."""
    periods = (0.1, 0.4, 0.1)
    series = [_measured(dt, 0.1, 16, i) for i, dt in enumerate(periods)]
    singles = [SDAE_R_ESTIMATORS[name]() for _ in periods]
    batch = singles[0].batched()
    batch.reset(len(periods))
    rows = np.arange(len(periods))
    for k in range(16):
        t = np.array([k * dt for dt in periods])
        z = np.array([s[k] for s in series])
        ctx = BatchRContext(t, z, z.copy(), np.stack([np.eye(2) * 0.01] * 3), np.full(3, 0.1))
        expected = [est.estimate(_ctx(t[u], z[u])) for u, est in enumerate(singles)]
        np.testing.assert_array_equal(batch.estimate(rows, ctx), np.stack(expected))
    assert [est.denoiser.sample_period_s for est in singles] == [0.1, 0.4, 0.1]


# --- explicit checkpoints, far periods, bad sets ---------------------------------------------------------------------


def test_an_explicit_checkpoint_is_used_at_every_period_with_a_warning_far_from_it(tmp_path):
    path = tmp_path / "only.safetensors"
    path.write_bytes(default_checkpoint_path("sdae").read_bytes())
    est = SdaeR(path)
    assert len(est.networks.denoisers) == 1
    with pytest.warns(UserWarning, match=r"are 4x from the nearest network .*`sdaenav train --period 0.4`"):
        for k, z in enumerate(_measured(0.4, 0.1, 12, 1)):
            est.estimate(_ctx(0.4 * k, z))
    assert est.denoiser.path == path.resolve()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one warning per network and process
        est.reset()
        for k, z in enumerate(_measured(0.4, 0.1, 12, 2)):
            est.estimate(_ctx(0.4 * k, z))


def _denoiser(window: int, period_s: float) -> WindowDenoiser:
    rng = np.random.default_rng(window)
    layers = [(rng.normal(size=(4, 2 * window)), np.zeros(4)), (rng.normal(size=(2 * window, 4)), np.zeros(2 * window))]
    return WindowDenoiser(layers, Normalisation("mean", 0.3), window, sample_period_s=period_s)


def test_a_network_set_needs_one_window_and_distinct_periods():
    with pytest.raises(CheckpointError, match="share one window length"):
        PeriodNetworks([_denoiser(10, 0.1), _denoiser(6, 0.4)])
    with pytest.raises(CheckpointError, match="same sample period"):
        PeriodNetworks([_denoiser(10, 0.4), _denoiser(10, 0.4)])
    nets = PeriodNetworks([_denoiser(10, 0.4), _denoiser(10, 1.6)])
    assert nets.periods_s == (0.4, 1.6) and nets.reference_index == 0


def test_a_checkpoint_with_a_bad_training_period_is_refused(tmp_path):
    from estimation.sdae_checkpoint import write_payload

    payload = read_payload(default_checkpoint_path("dae"))
    payload["config"] = {**payload["config"], "data": {**payload["config"]["data"], "dt_s": -0.4}}
    path = write_payload(payload, tmp_path / "bad.safetensors")
    with pytest.raises(CheckpointError, match="invalid training sample period"):
        read_inference_checkpoint(path)


# --- a residual the network cannot tell from its own motion floor ----------------------------------------------------


def test_a_residual_below_the_networks_motion_floor_yields_to_the_prior_instead_of_collapsing_r():
    """Real pedestrians (zara01, every second row: 0.8 s) with 5 cm of white noise, the 0.8 s network.

    Its training motions leave a 5.7 cm residual at no noise; these walkers leave less, so the residual falls
    below the calibration's low end, which inverts to an R at the floor (the geometric mean of R / sigma^2 over
    these 7 tracks: 0.004 with ``min_noise_share`` 0). Weighted by the share of noise in it, the windows count
    for little there and R stays near the nominal sigma, here the true one (1.01 with the default 0.5).
    """
    from conftest import ETH_UCY_DIR

    from estimation.training_data import read_eth_ucy

    sigma = 0.05
    tracks = [(t[::2], xy[::2]) for t, xy in read_eth_ucy(ETH_UCY_DIR / "crowds_zara01.txt").values() if len(t) >= 60]
    ratios = {}
    for share in (0.0, 0.5):
        logs = []
        for t, xy in tracks[:12]:
            est = SdaeR(min_noise_share=share)
            z = xy + sigma * np.random.default_rng(len(logs)).standard_normal(xy.shape)
            r = [est.estimate(_ctx(float(tk), zk, nominal=sigma))[0, 0] for tk, zk in zip(t, z, strict=True)]
            assert est.denoiser.sample_period_s == 0.8
            logs.extend(np.log(np.array(r[10:]) / sigma**2))
        ratios[share] = float(np.exp(np.mean(logs)))
    assert ratios[0.0] < 0.2, ratios
    assert 0.7 < ratios[0.5] < 1.5, ratios


def test_min_noise_share_is_checked_and_zero_is_the_unweighted_rule():
    with pytest.raises(ValueError, match="min_noise_share"):
        SdaeR(min_noise_share=1.5)
    measured = _measured(0.1, 0.05, 60, 4)
    weighted, plain = SdaeR(), SdaeR(min_noise_share=0.0)
    for k, z in enumerate(measured):  # at 0.1 s and 5 cm, noise is most of every residual: the same numbers
        np.testing.assert_array_equal(weighted.estimate(_ctx(0.1 * k, z, 0.05)), plain.estimate(_ctx(0.1 * k, z, 0.05)))


@pytest.mark.parametrize(("dt_s", "warns"), [(0.04, True), (0.06, False), (0.95, False), (1.0, True)])
def test_only_periods_beyond_the_grid_warn(dt_s, warns):
    """Below the 0.1 s network up to 2x is fine (R 0.93-0.97 at 0.05 s); above the 0.8 s one only 1.2x is."""
    est = SdaeR()
    est.networks._warned.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for k, z in enumerate(_measured(dt_s, 0.1, 12, 5)):
            est.estimate(_ctx(dt_s * k, z))
    assert any("from the nearest network" in str(w.message) for w in caught) == warns
