"""How close the SDAE's R comes to the true variance: mean R / sigma^2 of ``sdae`` and ``sdae-paper`` on white noise.

Run: ``.venv/bin/python benchmarks/bench_sdae_r.py [--seeds 10] [--samples 300] [--prior-weight W]``

Per seed, one clean constant-velocity path of ``--samples`` samples at 0.1 s (``training_data.clean_trajectories``)
plus white noise of sigma; each estimator sees the measurements one by one (as the tracker feeds it) and the
printed figure is the mean over seeds of mean(diag R) / sigma^2 over every sample after the first window, then in a
second table that of sigma^2 / diag R, the precision the filter weighs a measurement with (``SdaeR``'s
``precision_correction`` makes that one about 1, README "Why sdae is not the paper's literal rule"). Two
nominal sigmas: the true one, and 0.1 m for every sigma (3-5x off at the ends), where the prior at the nominal
sigma (``SdaeR.prior_weight``) pulls R towards it. Seeded: the same numbers on every run.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from estimation.r_base import RContext
from estimation.sdae_r import PaperSdaeR, SdaeR
from estimation.training_data import clean_trajectories

DT_S = 0.1  # sample period [s]
SIGMAS_M = (0.02, 0.05, 0.1, 0.2, 0.3)  # true noise sigmas [m]
FIXED_NOMINAL_M = 0.1  # the nominal sigma of the second block [m]
SKIP_SAMPLES = 10  # samples before the first window is full (R = nominal there)


def mean_r_ratio(estimator, sigma_m: float, nominal_m: float, seed: int, n_samples: int) -> tuple[float, float]:
    """Means over the samples after the first window of mean(diag R) / sigma^2 and of mean(sigma^2 / diag R)."""
    rng = np.random.default_rng(seed)
    truth = clean_trajectories("constant-velocity", 1, n_samples, rng)[0]
    z = truth + sigma_m * rng.standard_normal(truth.shape)
    estimator.reset()
    diag = [
        np.diag(
            estimator.estimate(RContext(t_s=k * DT_S, z=zk, z_pred=zk, hph=np.eye(2) * 0.01, nominal_sigma_m=nominal_m))
        )
        for k, zk in enumerate(z)
    ]
    d = np.array(diag)[SKIP_SAMPLES:]
    return float(np.mean(d)) / sigma_m**2, float(np.mean(sigma_m**2 / d))


def main(argv: list[str] | None = None) -> int:
    """Print one line per estimator and nominal sigma: mean R / sigma^2 at each sigma of SIGMAS_M."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="noisy paths per sigma (default 10)")
    parser.add_argument("--samples", type=int, default=300, help="samples per path (default 300)")
    parser.add_argument("--prior-weight", type=float, default=None, help="SdaeR.prior_weight (default: its default)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds: at least 1, got {args.seeds}")
    if args.samples <= SKIP_SAMPLES:
        parser.error(f"--samples: more than the first window ({SKIP_SAMPLES}), got {args.samples}")
    try:
        sdae = SdaeR() if args.prior_weight is None else SdaeR(prior_weight=args.prior_weight)
    except ValueError as exc:
        parser.error(f"--prior-weight: {exc}")
    try:
        _print_ratios(sdae, args.seeds, args.samples)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def _print_ratios(sdae: SdaeR, seeds: int, samples: int) -> None:
    """Two tables, mean R / sigma^2 and mean sigma^2 / R (the precision the filter weighs with): one line each per
    nominal sigma and estimator."""
    rows = ((f"sdae (prior_weight {sdae.prior_weight:g})", sdae), ("sdae-paper", PaperSdaeR()))
    table = {}
    for nominal in ("true", FIXED_NOMINAL_M):
        for label, estimator in rows:
            for s in SIGMAS_M:
                pairs = [mean_r_ratio(estimator, s, s if nominal == "true" else nominal, seed, samples)
                         for seed in range(seeds)]  # fmt: skip
                table[nominal, label, s] = np.mean(pairs, axis=0)
    sigmas = ", ".join(f"{s:g}" for s in SIGMAS_M)
    for i, what in enumerate(("mean R / sigma^2", "mean sigma^2 / R")):
        print(f"{what} at sigma [m] = {sigmas}")
        for nominal in ("true", FIXED_NOMINAL_M):
            for label, _ in rows:
                values = " ".join(f"{table[nominal, label, s][i]:.2f}" for s in SIGMAS_M)
                print(f"nominal {nominal!s:>4}: {label:26s} {values}")


if __name__ == "__main__":
    raise SystemExit(main())
