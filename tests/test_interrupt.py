"""Ctrl-C at chosen moments of ``sdaenav run``: an honest ``episode.json``, whole ticks only, exit status 130.

A ``KeyboardInterrupt`` is injected by monkeypatching the function that runs at that moment; the "second Ctrl-C"
cases deliver a real SIGINT to this process from inside a patched function (no sleeps, no timing).
"""

import json
import os
import signal

import pytest

import sim.episode
import sim.outputs
import sim.plot_worker
import sim.plots
from sim.cli import main

BASE_ARGS = ["run", "paper_scenario3", "--duration", "2", "--estimator", "ground-truth", "--planner", "go-to-goal",
             "--no-record"]  # fmt: skip
NUM_OBSTACLES = 1  # paper_scenario3 has one moving obstacle


pytestmark = pytest.mark.usefixtures("ctrl_c_handled")  # Python's own SIGINT handler (conftest.py)


def _run(tmp_path, *extra: str) -> tuple[int, dict]:
    out = tmp_path / "ep"
    code = main([*BASE_ARGS, "--out", str(out), *extra])
    summary = json.loads((out / "episode.json").read_text())
    return code, summary


def _csv_rows(path) -> list[str]:
    text = path.read_text()
    assert text.endswith("\n"), f"{path.name} ends inside a line"
    return text.splitlines()[1:]


def _assert_whole_ticks(tmp_path, summary: dict) -> int:
    """The CSVs hold exactly the ticks episode.json counts, every one complete; returns that count."""
    out = tmp_path / "ep"
    ticks = summary["metrics"]["ticks"]
    robot, obstacles = _csv_rows(out / "robot.csv"), _csv_rows(out / "obstacles.csv")
    assert len(robot) == ticks
    assert len(obstacles) == ticks * NUM_OBSTACLES
    assert [r.split(",")[0] for r in robot] == [o.split(",")[0] for o in obstacles]  # same times, same order
    assert not list(out.glob(f"*{sim.outputs.TEMP_SUFFIX}*"))  # no half-written temporaries left
    return ticks


def _interrupt_on_call(monkeypatch, owner, name: str, call: int) -> None:
    """Make the ``call``-th call (1-based) of ``owner.name`` raise KeyboardInterrupt instead of running."""
    original = getattr(owner, name)
    calls = {"n": 0}

    def wrapped(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)


def _sigint_then(monkeypatch, owner, name: str) -> None:
    """Send this process a real SIGINT from inside ``owner.name`` (then let it run), as a second Ctrl-C would."""
    original = getattr(owner, name)

    def wrapped(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)


def test_ctrl_c_during_start_up_leaves_an_interrupted_record(tmp_path, monkeypatch, capsys):
    _interrupt_on_call(monkeypatch, sim.episode, "make_environment", 1)
    code, summary = _run(tmp_path)
    assert code == 130
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "start-up"
    assert summary["metrics"]["ticks"] == 0
    assert summary["seed"] == 3 and summary["planner"] == "go-to-goal"
    assert "interrupted" in capsys.readouterr().err


def test_ctrl_c_before_the_first_tick(tmp_path, monkeypatch):
    _interrupt_on_call(monkeypatch, sim.episode, "planning_problem", 1)
    code, summary = _run(tmp_path)
    assert code == 130
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "loop"
    assert _assert_whole_ticks(tmp_path, summary) == 0


def test_ctrl_c_before_the_mpc_was_reset(tmp_path, monkeypatch):
    # the MPC's statistics exist only after its reset: an interrupt before it must still leave the record
    _interrupt_on_call(monkeypatch, sim.episode, "planning_problem", 1)
    out = tmp_path / "ep"
    code = main([*BASE_ARGS[:-3], "--planner", "mpc", "--no-record", "--out", str(out)])
    summary = json.loads((out / "episode.json").read_text())
    assert code == 130 and summary["status"] == "interrupted" and summary["planner"] == "mpc"
    assert summary["metrics"]["planner_statistics"] == {}


def test_ctrl_c_in_the_loop_keeps_the_ticks_done(tmp_path, monkeypatch):
    _interrupt_on_call(monkeypatch, sim.episode.EpisodeRunner, "_tick", 8)
    code, summary = _run(tmp_path, "--plot")
    assert code == 130
    assert summary["status"] == "interrupted"
    assert _assert_whole_ticks(tmp_path, summary) == 7
    assert summary["metrics"]["sim_time_s"] == pytest.approx(0.6, abs=1e-6)
    assert (tmp_path / "ep" / "episode.png").stat().st_size > 10_000  # the picture of the ticks done
    assert "episode.png" in summary["outputs"]


def test_ctrl_c_between_the_two_csv_files_cuts_the_half_tick(tmp_path, monkeypatch):
    # EpisodeWriter._write: call 1, 2 are the headers, then two per tick; call 10 is tick 4's obstacle rows
    _interrupt_on_call(monkeypatch, sim.outputs.EpisodeWriter, "_write", 10)
    code, summary = _run(tmp_path)
    assert code == 130
    assert _assert_whole_ticks(tmp_path, summary) == 3


def test_ctrl_c_while_drawing_the_picture_here(tmp_path, monkeypatch):
    def half_a_picture(ticks, scenario, status, path, *args):
        path.write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt

    def no_helper(self, *args):
        self.error = "no helper in this test"
        return False

    monkeypatch.setattr(sim.plot_worker.PictureWorker, "draw", no_helper)  # the episode draws the picture itself
    monkeypatch.setattr(sim.plots, "plot_episode", half_a_picture)
    with pytest.warns(RuntimeWarning, match="no helper in this test"):
        code, summary = _run(tmp_path, "--plot")
    assert code == 130
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "picture"
    assert summary["metrics"]["ticks"] > 0 and _assert_whole_ticks(tmp_path, summary) > 0
    assert not (tmp_path / "ep" / "episode.png").exists()
    assert "episode.png" not in summary["outputs"]


def test_ctrl_c_while_the_helper_draws_the_picture(tmp_path, monkeypatch):
    """A Ctrl-C while the episode waits for its picture's helper process: the helper is killed, no picture."""
    helpers = []
    start = sim.plot_worker.PictureWorker.__init__

    def started(self):
        start(self)
        proc, wait = self._proc, self._proc.communicate
        calls = {"n": 0}

        def interrupted_wait(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == 1:  # the wait for the picture: the helper has written part of it, then Ctrl-C
                (tmp_path / "ep" / f"episode{sim.outputs.TEMP_SUFFIX}.png").write_bytes(b"\x89PNG half")
                raise KeyboardInterrupt
            return wait(*args, **kwargs)

        proc.communicate = interrupted_wait
        helpers.append(proc)

    monkeypatch.setattr(sim.plot_worker.PictureWorker, "__init__", started)
    code, summary = _run(tmp_path, "--plot")
    assert code == 130
    assert len(helpers) == 1 and helpers[0].returncode is not None  # killed and reaped
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "picture"
    assert _assert_whole_ticks(tmp_path, summary) > 0  # no temporary left either
    assert not (tmp_path / "ep" / "episode.png").exists()
    assert "episode.png" not in summary["outputs"]
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "picture"
    assert summary["metrics"]["ticks"] > 0 and _assert_whole_ticks(tmp_path, summary) > 0
    assert not (tmp_path / "ep" / "episode.png").exists()
    assert "episode.png" not in summary["outputs"]


def test_a_second_ctrl_c_while_closing_cannot_lose_the_record(tmp_path, monkeypatch):
    _interrupt_on_call(monkeypatch, sim.episode.EpisodeRunner, "_tick", 5)
    _sigint_then(monkeypatch, sim.episode, "episode_metrics")  # the second Ctrl-C, while finishing
    code, summary = _run(tmp_path)
    assert code == 130
    assert summary["status"] == "interrupted"
    assert _assert_whole_ticks(tmp_path, summary) == 4


def test_ctrl_c_while_finishing_a_finished_episode_says_so(tmp_path, monkeypatch):
    _sigint_then(monkeypatch, sim.episode, "episode_metrics")
    code, summary = _run(tmp_path, "--plot")
    assert code == 130
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "closing"
    assert summary["metrics"]["ticks"] == 21  # the whole 2 s episode ran (ticks at t = 0, 0.1, ..., 2.0)
    assert _assert_whole_ticks(tmp_path, summary) == 21
    assert not (tmp_path / "ep" / "episode.png").exists()  # the picture is skipped once Ctrl-C was pressed


def test_a_rerun_replaces_the_outputs_of_an_earlier_run(tmp_path, capsys):
    out = tmp_path / "ep"
    assert main([*BASE_ARGS, "--duration", "0.5", "--out", str(out), "--plot"]) == 0
    (out / "notes.txt").write_text("the user's own file")
    capsys.readouterr()
    assert main([*BASE_ARGS, "--duration", "0.5", "--out", str(out), "--no-plot"]) == 0
    captured = capsys.readouterr()
    assert "removed the outputs of an earlier run" in captured.err and "episode.png" in captured.err
    summary = json.loads((out / "episode.json").read_text())
    assert summary["outputs"] == ["episode.json", "robot.csv", "obstacles.csv"]
    assert not (out / "episode.png").exists() and (out / "notes.txt").exists()
    assert "episode.png" not in captured.out


def test_summary_and_picture_are_written_by_rename(tmp_path, monkeypatch):
    seen = []
    real_replace = os.replace

    def spy(src, dst):
        seen.append((os.path.basename(src), os.path.basename(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(sim.outputs.os, "replace", spy)
    code, _ = _run(tmp_path, "--plot", "--duration", "0.5")
    assert code == 0
    assert ("episode.part.json", "episode.json") in seen and ("episode.part.png", "episode.png") in seen


def test_a_process_that_ignores_ctrl_c_keeps_ignoring_it_in_the_loop(tmp_path, monkeypatch):
    # a pool worker (the sweep's) ignores SIGINT, its parent handles it: the episode must not end as interrupted
    _sigint_then(monkeypatch, sim.episode.EpisodeRunner, "_tick")
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        code, summary = _run(tmp_path, "--duration", "0.5")
    finally:
        signal.signal(signal.SIGINT, previous)
    assert code == 0 and summary["status"] == "timeout"
    assert signal.getsignal(signal.SIGINT) is previous


def test_a_real_sigint_to_a_running_sdaenav_process(tmp_path):
    """The real CLI in a subprocess, SIGINT once its CSV has rows: exit 130, an interrupted record, whole ticks."""
    import subprocess
    import sys
    import time

    out = tmp_path / "sub"
    cmd = [sys.executable, "-m", "sim.cli", "run", "paper_scenario1", "--duration", "120", "--estimator",
           "ground-truth", "--planner", "go-to-goal", "--no-record", "--no-plot", "--out", str(out)]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": "disable"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and proc.poll() is None:
            robot = out / "robot.csv"
            if robot.is_file() and robot.read_text().count("\n") > 20:  # may be mid-write: count lines only
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 130, proc.stderr.read().decode()
    summary = json.loads((out / "episode.json").read_text())
    assert summary["status"] == "interrupted" and summary["interrupted_during"] == "loop"
    ticks = summary["metrics"]["ticks"]
    assert ticks > 0 and len(_csv_rows(out / "robot.csv")) == ticks
    assert len(_csv_rows(out / "obstacles.csv")) == 3 * ticks  # paper scenario 1: three obstacles, every tick
