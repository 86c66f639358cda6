"""The picture's helper process (``sim.plot_worker``): the same picture as drawn in-process, failures fall back to
drawing it in-process, and no helper outlives its episode."""

import json
import os
import subprocess
import sys
import warnings

import pytest

import sim.plot_worker
import sim.plots
from sim.config import SCENARIO_DIR
from sim.episode import EpisodeSettings, run_episode
from sim.plot_worker import PictureWorker
from sim.scenario import load_scenario


def _episode(out, background: bool):
    scenario = load_scenario(SCENARIO_DIR / "paper_scenario3.toml").with_overrides(duration_s=1.0)
    settings = EpisodeSettings(seed=0, estimator="ground-truth", planner="go-to-goal", out_dir=out, plot=True,
                               plot_in_background=background)  # fmt: skip
    return run_episode(scenario, settings)


def test_the_helper_draws_the_very_picture_the_episode_would(tmp_path, monkeypatch):
    _episode(tmp_path / "here", background=False)
    here = (tmp_path / "here" / "episode.png").read_bytes()
    assert here.startswith(b"\x89PNG") and len(here) > 10_000

    def not_here(*args, **kwargs):
        raise AssertionError("the parent drew the picture: the helper should have")

    monkeypatch.setattr(sim.plots, "plot_episode", not_here)  # the child has its own, unpatched copy
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback would warn
        result = _episode(tmp_path / "helper", background=True)
    assert (tmp_path / "helper" / "episode.png").read_bytes() == here
    assert "episode.png" in json.loads((tmp_path / "helper" / "episode.json").read_text())["outputs"]
    assert result.status == "timeout"


def test_a_failing_helper_leaves_the_picture_to_the_episode(tmp_path, monkeypatch):
    failing = (sys.executable, "-c", "import sys; sys.stdin.buffer.read(); sys.exit('no fonts today')")
    monkeypatch.setattr(sim.plot_worker, "COMMAND", failing)
    with pytest.warns(RuntimeWarning, match=r"picture process failed \(exit 1\): no fonts today"):
        _episode(tmp_path / "ep", background=True)
    assert (tmp_path / "ep" / "episode.png").stat().st_size > 10_000


def test_a_helper_that_cannot_start_leaves_the_picture_to_the_episode(tmp_path, monkeypatch):
    monkeypatch.setattr(sim.plot_worker, "COMMAND", (str(tmp_path / "no-such-python"),))
    with pytest.warns(RuntimeWarning, match="could not start the picture process"):
        _episode(tmp_path / "ep", background=True)
    assert (tmp_path / "ep" / "episode.png").stat().st_size > 10_000


def test_a_helper_ends_at_end_of_input_and_when_closed():
    env = {**os.environ, "PYTHONPATH": sim.plot_worker._ROOT}
    done = subprocess.run(list(sim.plot_worker.COMMAND), stdin=subprocess.DEVNULL, capture_output=True, env=env,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr.decode()
    worker = PictureWorker()
    proc = worker._proc
    worker.close()
    worker.close()  # twice is harmless
    assert proc.returncode is not None  # killed and reaped, not left running
    assert worker.draw([], None, "timeout", sim.plot_worker.Path("unused.png"), 0.2) is False
    assert worker.error == "the picture process was closed"


def test_sdaenav_run_never_imports_matplotlib_itself(tmp_path):
    """The CLI's episode leaves the picture to the helper: its own process never pays for matplotlib."""
    out = tmp_path / "ep"
    args = ["run", "paper_scenario3", "--duration", "1", "--estimator", "ground-truth", "--planner", "go-to-goal",
            "--no-record", "--plot", "--out", str(out)]  # fmt: skip
    code = f"import sys; from sim.cli import main; c = main({args!r}); print(c, 'matplotlib' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MUJOCO_GL": "disable"})  # fmt: skip
    assert done.stdout.strip().splitlines()[-1] == "0 False", done.stderr
    assert (out / "episode.png").stat().st_size > 10_000


def test_a_helper_that_hangs_is_given_up_on(tmp_path, monkeypatch):
    hanging = (sys.executable, "-c", "import sys, time; sys.stdin.buffer.read(); time.sleep(600)")
    monkeypatch.setattr(sim.plot_worker, "COMMAND", hanging)
    monkeypatch.setattr(sim.plot_worker, "DRAW_TIMEOUT_S", 1.0)
    with pytest.warns(RuntimeWarning, match="took longer than 1 s"):
        _episode(tmp_path / "ep", background=True)
    assert (tmp_path / "ep" / "episode.png").stat().st_size > 10_000
