"""Rerun recordings: write a hand-made episode, read it back, check the entity tree, rows per tick and blueprint."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from estimation.interfaces import PredictedPath, TrackEstimate
from sim.recording import (
    CHI2_95_2D_RADIUS,
    LAYER_Z_M,
    MIN_ELLIPSE_SEMI_AXIS_M,
    PLOTS,
    EpisodeRecorder,
    circle_strip,
    classify_hits,
    covariance_ellipses,
    entity_rows,
    format_recording_summary,
    open_viewer,
    prediction_steps,
    recording_id_for,
    recording_name_for,
    recording_summary,
)
from sim.records import ScanRecord, TickRecord
from sim.scenario import scenario_from_dict

NUM_TICKS = 5
NUM_RAYS = 36
DT_S = 0.1
TRACK_2_LAST_TICK = 2  # track 2 disappears after this tick


def _scenario():
    return scenario_from_dict(
        {
            "name": "rec-test",
            "seed": 3,
            "arena": {"x_min": -1.0, "x_max": 10.0, "y_min": -1.0, "y_max": 8.0},
            "robot": {"start": [0.0, 0.0], "goal": [8.0, 6.0]},
            "static_obstacles": [
                {"name": "crate", "shape": "box", "center": [4.0, 1.0], "size": [0.5, 0.3], "yaw_rad": 0.4},
                {"name": "pillar", "shape": "cylinder", "center": [2.0, 5.0], "radius_m": 0.4},
            ],
            "moving_obstacles": [
                {"name": "walker_a", "radius_m": 0.3, "motion": {"model": "constant_velocity", "start": [5.0, 5.0]}},
                {"name": "walker_b", "radius_m": 0.4, "motion": {"model": "constant_velocity", "start": [7.0, 2.0]}},
            ],
        },
        "test",
    )


def _tick(k: int, rng: np.random.Generator) -> TickRecord:
    t = k * DT_S
    pose = np.array([0.3 * k, 0.2 * k, 0.1 * k])
    angles = pose[2] + np.linspace(0.0, 2 * np.pi, NUM_RAYS, endpoint=False)
    hit = rng.random(NUM_RAYS) < 0.6
    hit[:3] = [True, False, True]  # always some of each
    ranges = np.where(hit, rng.uniform(0.5, 4.5, NUM_RAYS), 5.0)
    obstacles = np.array([[5.0 - 0.2 * k, 5.0], [7.0, 2.0 + 0.1 * k]])
    tracks, predictions = [], []
    for tid, xy in ((1, obstacles[0]), (2, obstacles[1])):
        if tid == 2 and k > TRACK_2_LAST_TICK:
            continue
        cov = np.diag([0.04, 0.01, 0.1, 0.1])
        cov[0, 1] = cov[1, 0] = 0.01
        tr = TrackEstimate(tid, xy + 0.05, np.array([-0.2, 0.1]), cov, measurement_cov=np.eye(2) * 0.01)
        tracks.append(tr)
        means = xy[None, :] + np.arange(1, 11)[:, None] * DT_S * tr.velocity_mps[None, :]
        covs = np.stack([cov[:2, :2] * (1 + 0.2 * i) for i in range(10)])
        predictions.append(PredictedPath(tid, t + DT_S * np.arange(1, 11), means, covs, 0.3))
    plan = None if k == 1 else np.stack([np.linspace(pose[0], 8.0, 8), np.linspace(pose[1], 6.0, 8)], axis=1)
    return TickRecord(
        t_s=t,
        pose=pose,
        v_mps=0.5,
        omega_radps=0.1,
        goal_dist_m=float(np.hypot(8.0 - pose[0], 6.0 - pose[1])),
        min_clearance_m=np.inf if k == 0 else 1.5 - 0.1 * k,
        estimator_ms=0.3,
        planner_ms=2.0,
        obstacle_ids=np.array([0, 1]),
        obstacle_names=("walker_a", "walker_b"),
        obstacle_xy_m=obstacles,
        obstacle_radii_m=np.array([0.3, 0.4]),
        scan=ScanRecord(pose[:2].copy(), angles, ranges, hit, 5.0),
        detections_m=obstacles + rng.normal(0.0, 0.05, obstacles.shape) if k != 3 else np.empty((0, 2)),
        tracks=tracks,
        predictions=predictions,
        planned_path_m=plan,
    )


def _ticks():
    rng = np.random.default_rng(0)
    return [_tick(k, rng) for k in range(NUM_TICKS)]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "episode.rrd"
    scenario = _scenario()
    # flush_every_ticks=2: rows reach the file in several send_columns batches plus the final flush
    with EpisodeRecorder(path, scenario, robot_radius_m=0.25, flush_every_ticks=2) as recorder:
        recorder.log_static()
        for tick in _ticks():
            recorder.log_tick(tick)
    recorder.close()  # idempotent
    return path, scenario, recording_summary(path)


def _column(path, entity, component):
    """Rows of one component of one entity on the ``tick`` timeline, as {tick: value} (static rows left out)."""
    return {k: v for k, v in entity_rows(path, entity, component).items() if k is not None}


PER_TICK = [
    "world/robot",
    "world/robot/path",
    "world/rays/hits",
    "world/rays/obstacle_hits",
    "world/rays/misses",
    "world/obstacles/walker_a/truth",
    "world/obstacles/walker_a/label",
    "world/obstacles/walker_b/truth",
    "world/detections",
    "world/tracks/1/estimate",
    "world/tracks/1/covariance",
    "world/tracks/1/prediction",
    "world/plan",
    "metrics/clearance_m",
    "metrics/goal_dist_m",
    "metrics/speed_mps",
    "metrics/omega_radps",
    "timing/estimator_ms",
    "timing/planner_ms",
]
STATIC = ["world", "world/arena", "world/static/crate", "world/static/pillar", "world/start", "world/goal"]


def test_ids_and_timelines(recorded):
    path, scenario, summary = recorded
    assert summary["application_id"] == "sdaenav"
    assert summary["recording_id"] == recording_id_for(scenario)
    assert summary["num_ticks"] == NUM_TICKS
    assert summary["sim_time_s"] == pytest.approx([0.0, (NUM_TICKS - 1) * DT_S])
    assert {"sim_time", "tick"} <= set(summary["timelines"])
    assert "log_time" not in summary["timelines"]


def test_static_entities(recorded):
    entities = recorded[2]["entities"]
    for entity in STATIC:
        assert entities[entity]["static_rows"] >= 1, entity
    for entity in PER_TICK:
        if entity.startswith(("metrics/", "timing/")):
            assert entities[entity]["static_rows"] == 1, entity  # the series style


def test_one_row_per_tick(recorded):
    entities = recorded[2]["entities"]
    for entity in PER_TICK:
        assert entities[entity]["rows"] == NUM_TICKS, entity


def test_disappearing_track_is_cleared(recorded):
    entities = recorded[2]["entities"]
    for part in ("estimate", "covariance", "prediction"):
        assert entities[f"world/tracks/2/{part}"]["rows"] == TRACK_2_LAST_TICK + 1
    assert entities["world/tracks/2"]["rows"] == 1  # the recursive Clear
    assert "world/tracks/1" not in entities  # never cleared


def test_blueprint_embedded(recorded):
    views = recorded[2]["blueprint_views"]
    assert "3D" in views
    assert "TimeSeries" in views


def test_summary_text(recorded):
    text = format_recording_summary(recorded[2])
    assert "world/rays/hits" in text and f"{NUM_TICKS} ticks" in text


def test_same_scenario_same_recording_id():
    assert recording_id_for(_scenario()) == recording_id_for(_scenario())
    assert recording_id_for(_scenario()) != recording_id_for(_scenario().with_overrides(seed=4))


def test_covariance_ellipse_is_95_percent_contour():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
    means = rng.normal(size=(4, 2))
    ellipses = covariance_ellipses(means, covs)
    for m, p, e in zip(means, covs, ellipses, strict=True):
        d = e - m
        mahalanobis_sq = np.einsum("ni,ij,nj->n", d, np.linalg.inv(p), d)
        np.testing.assert_allclose(mahalanobis_sq, CHI2_95_2D_RADIUS**2, rtol=1e-9)
    assert CHI2_95_2D_RADIUS**2 == pytest.approx(5.991464547107979)  # scipy.stats.chi2.ppf(0.95, 2)


def test_open_viewer_headless(recorded, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    message = open_viewer(recorded[0])
    assert "rerun" in message and str(recorded[0]) in message and "--web-viewer" in message


def test_closed_recorder_rejects_ticks(tmp_path):
    recorder = EpisodeRecorder(tmp_path / "x.rrd", _scenario(), robot_radius_m=0.25)
    recorder.close()
    with pytest.raises(RuntimeError):
        recorder.log_tick(_tick(0, np.random.default_rng(0)))
    assert recording_summary(tmp_path / "x.rrd")["num_ticks"] == 0


def _xy_rows(strips):
    """The (x, y) of every strip of one row, dropping the layer z."""
    return [np.array(strip)[:, :2] for strip in strips]


def test_logged_geometry_reads_back(recorded):
    path = recorded[0]
    ticks = _ticks()
    rays = {kind: _column(path, f"world/rays/{kind}", "LineStrips3D:strips") for kind in ("hits", "obstacle_hits",
                                                                                       "misses")}  # fmt: skip
    for k, tick in enumerate(ticks):
        ends = tick.scan.endpoints()
        kinds = classify_hits(ends, tick.scan.hit, tick.obstacle_xy_m, tick.obstacle_radii_m)
        for kind, code in (("hits", 1), ("obstacle_hits", 2), ("misses", 0)):
            got = _xy_rows(rays[kind][k])
            assert len(got) == np.count_nonzero(kinds == code)
            if got:
                np.testing.assert_allclose(np.array(got)[:, 1], ends[kinds == code], atol=1e-5)
                np.testing.assert_allclose(np.array(got)[:, 0], np.broadcast_to(tick.pose[:2], (len(got), 2)))
    cov = _column(path, "world/tracks/1/covariance", "LineStrips3D:strips")
    track = ticks[0].tracks[0]
    expected = covariance_ellipses(track.position_m, track.covariance[:2, :2], min_semi_axis_m=MIN_ELLIPSE_SEMI_AXIS_M)
    np.testing.assert_allclose(_xy_rows(cov[0])[0], expected[0], atol=1e-5)
    prediction = _column(path, "world/tracks/1/prediction", "LineStrips3D:strips")
    assert len(prediction[0]) == 1  # the predicted path
    np.testing.assert_allclose(_xy_rows(prediction[0])[0][1:], ticks[0].predictions[0].means_m, atol=1e-5)
    plan = _column(path, "world/plan", "LineStrips3D:strips")
    assert plan[1] == [] and len(plan[0]) == 1  # no plan at tick 1
    detections = _column(path, "world/detections", "Points3D:positions")
    assert detections[3] == [] and len(detections[0]) == 2
    clearance = _column(path, "metrics/clearance_m", "Scalars:scalars")
    assert np.isnan(clearance[0][0]) and clearance[1][0] == pytest.approx(1.4)


def test_world_coordinates_without_a_flip(recorded):
    """Positions read back are world (x, y) in metres; ``world`` is z-up view coordinates, nothing is transformed."""
    path = recorded[0]
    ticks = _ticks()
    for chunk in RrdReader(path).stream():
        assert not any(c.startswith("Transform3D:") for c in chunk.to_record_batch().schema.names), chunk.entity_path
    assert entity_rows(path, "world", "ViewCoordinates:xyz")[None] is not None
    robot = _column(path, "world/robot", "LineStrips3D:strips")
    estimate = _column(path, "world/tracks/1/estimate", "Points3D:positions")
    for k, tick in enumerate(ticks):
        circle = np.array(robot[k][0])
        np.testing.assert_allclose(circle[:-1, :2].mean(axis=0), tick.pose[:2], atol=1e-5)
        np.testing.assert_allclose(circle[:, 2], LAYER_Z_M["robot"], atol=1e-6)
        np.testing.assert_allclose(np.array(estimate[k][0])[:2], tick.tracks[0].position_m, atol=1e-5)
    start = entity_rows(path, "world/start", "Points3D:positions")[None]
    np.testing.assert_allclose(np.array(start[0])[:2], [0.0, 0.0])
    goal = entity_rows(path, "world/goal", "Points3D:positions")[None]
    np.testing.assert_allclose(np.array(goal[0])[:2], [8.0, 6.0])


def test_names_and_labels_agree(recorded):
    """Obstacles are named as in the scenario in both path and label; tracks are "track <id>" under tracks/<id>."""
    path, scenario, summary = recorded
    names = [o.name for o in scenario.moving_obstacles]
    for k, name in enumerate(names):
        assert entity_rows(path, f"world/obstacles/{name}/label", "Points3D:labels")[None] == [name]
        anchor = np.array(_column(path, f"world/obstacles/{name}/label", "Points3D:positions")[0][0])[:2]
        centre = _ticks()[0].obstacle_xy_m[k]
        radius = scenario.moving_obstacles[k].radius_m
        assert anchor[1] < centre[1] - radius  # hangs below the circle, clear of the track at its centre
        assert abs(anchor[0] - centre[0]) < 1e-6
    for tid in (1, 2):
        assert entity_rows(path, f"world/tracks/{tid}/estimate", "Points3D:labels")[None] == [f"track {tid}"]
    assert not any(e.startswith("world/obstacles/0") or e.startswith("world/obstacles/1") for e in summary["entities"])


def test_track_keeps_its_colour_everywhere(recorded):
    path = recorded[0]
    colour = entity_rows(path, "world/tracks/1/estimate", "Points3D:colors")[None][0]
    assert colour == entity_rows(path, "world/tracks/1/covariance", "LineStrips3D:colors")[None][0]
    assert colour >> 8 == entity_rows(path, "world/tracks/1/prediction", "LineStrips3D:colors")[None][0] >> 8
    assert colour >> 8 == entity_rows(path, "world/tracks/1/prediction/ellipses", "LineStrips3D:colors")[None][0] >> 8
    assert colour == entity_rows(path, "tracking/error_m/1", "SeriesLines:colors")[None][0]
    other = entity_rows(path, "world/tracks/2/estimate", "Points3D:colors")[None][0]
    assert other != colour


def test_small_covariance_drawn_at_a_visible_size_with_its_shape():
    """A 2 cm x 1 cm 95% ellipse at 30 degrees is magnified to a 0.15 m major semi-axis, ratio and axes kept."""
    angle = np.radians(30.0)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    semi = np.array([0.02, 0.01])  # 95% semi-axes [m]
    cov = rot @ np.diag((semi / CHI2_95_2D_RADIUS) ** 2) @ rot.T
    ellipse = covariance_ellipses(np.array([1.0, 2.0]), cov, min_semi_axis_m=MIN_ELLIPSE_SEMI_AXIS_M)[0]
    d = ellipse - [1.0, 2.0]
    radii = np.linalg.norm(d, axis=1)
    assert radii.max() == pytest.approx(MIN_ELLIPSE_SEMI_AXIS_M, rel=0.01)
    assert radii.min() == pytest.approx(MIN_ELLIPSE_SEMI_AXIS_M / 2, rel=0.02)
    major = d[np.argmax(radii)]
    assert abs(abs(np.dot(major / np.linalg.norm(major), rot[:, 0])) - 1.0) < 1e-3
    big = covariance_ellipses(np.zeros(2), np.eye(2), min_semi_axis_m=MIN_ELLIPSE_SEMI_AXIS_M)[0]
    assert np.linalg.norm(big, axis=1).max() == pytest.approx(CHI2_95_2D_RADIUS)  # large ones are left as they are


def test_recorded_ellipses_are_visible_and_predictions_ahead(recorded):
    """Every drawn ellipse is at least the minimum size; the prediction has ellipses at 0.5 and 1 s (2 s is past
    the 1 s horizon), centred on the predicted means at those times."""
    path = recorded[0]
    ticks = _ticks()
    cov = _column(path, "world/tracks/1/covariance", "LineStrips3D:strips")
    ell = _column(path, "world/tracks/1/prediction/ellipses", "LineStrips3D:strips")
    for k, tick in enumerate(ticks):
        ring = _xy_rows(cov[k])[0]
        assert np.linalg.norm(ring - tick.tracks[0].position_m, axis=1).max() >= MIN_ELLIPSE_SEMI_AXIS_M - 1e-6
        rings = _xy_rows(ell[k])
        pred = tick.predictions[0]
        assert len(rings) == 2
        for ring_k, ahead in zip(rings, (0.5, 1.0), strict=True):
            step = int(np.argmin(np.abs(pred.times_s - (tick.t_s + ahead))))
            np.testing.assert_allclose(ring_k[:-1].mean(axis=0), pred.means_m[step], atol=1e-5)
    assert prediction_steps(np.arange(1, 31) * 0.1, 0.0) == [4, 9, 19]
    assert prediction_steps(np.empty(0), 0.0) == []


def test_ray_classes():
    ends = np.array([[1.0, 0.0], [3.0, 0.0], [0.0, 5.0], [9.0, 9.0]])
    kinds = classify_hits(ends, np.array([True, True, False, True]), np.array([[3.3, 0.0]]), np.array([0.3]))
    assert kinds.tolist() == [1, 2, 0, 1]


def test_blueprint_is_top_down_with_one_plot_per_unit(recorded):
    views = recorded[2]["blueprint_views"]
    assert views.count("TimeSeries") == len(PLOTS) and "3D" in views and "TextLog" in views and "2D" not in views
    found = {}
    reader = RrdReader(recorded[0])
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            for col in ("TimePanelBlueprint:timeline", "EyeControls3D:eye_up", "EyeControls3D:position"):
                if col in batch.schema.names:
                    found[col] = batch.column(col).to_pylist()[0][0]
    assert found["TimePanelBlueprint:timeline"] == "sim_time"
    assert found["EyeControls3D:eye_up"] == [0.0, 1.0, 0.0]
    eye = found["EyeControls3D:position"]
    assert eye[2] > 5.0 and eye[:2] == pytest.approx([4.5, 3.5])  # above the arena's centre


def test_series_styles_and_zero_line(recorded):
    path = recorded[0]
    zero = _column(path, "metrics/zero_m", "Scalars:scalars")
    assert sorted(zero) == [0, NUM_TICKS - 1] and all(v == [0.0] for v in zero.values())
    errors = _column(path, "tracking/error_m/1", "Scalars:scalars")
    assert len(errors) == NUM_TICKS and all(0.0 < v[0] < 0.1 for v in errors.values())  # the track is 7 cm off
    assert entity_rows(path, "tracking/error_m/1", "SeriesLines:names")[None] == ["track 1"]


def test_track_births_and_deletions_are_events(recorded):
    path, _, summary = recorded
    texts = [(e["tick"], e["text"]) for e in summary["events"] if e["entity"] == "events/tracks"]
    assert texts[0][0] == 0 and texts[0][1] == "track 1 born at (5.05, 5.05) m"
    assert (TRACK_2_LAST_TICK + 1, "track 2 deleted at (7.05, 2.25) m after 0.3 s") in texts
    markers = _column(path, "world/events/tracks", "Points3D:positions")
    assert len(markers[0]) == 2 and len(markers[TRACK_2_LAST_TICK + 1]) == 3


def test_two_estimators_make_two_recordings():
    s = _scenario()
    assert recording_id_for(s, "sdae", "mpc") != recording_id_for(s, "ekf-fixed", "mpc")
    assert recording_name_for(s, "sdae", "mpc") == "sdae | mpc | rec-test | seed 3"


def test_trail_keeps_the_newest_points():
    from sim.recording import _Trail

    trail = _Trail(3)
    for i in range(10):
        trail.append(float(i), 0.0)
        trail.append(float(i), 0.0)  # a repeated position is not added
        np.testing.assert_array_equal(trail.points()[:, 0], np.arange(max(i - 2, 0), i + 1))


def test_plans_discs_and_events_read_back(tmp_path):
    """The global path gets a row only when it changes (a tick without one keeps it); events keep their levels."""
    from dataclasses import replace

    from sim.records import EventRecord

    rng = np.random.default_rng(0)
    first, second = np.array([[0.0, 0.0], [4.0, 3.0], [8.0, 6.0]]), np.array([[0.0, 0.0], [5.0, 2.0], [8.0, 6.0]])
    global_paths = [first, first, None, second, second]
    discs = np.array([[5.0, 5.0, 0.9], [7.0, 2.0, 1.1]])
    events = {1: (EventRecord("planner", "INFO", "re-planned"),), 2: (EventRecord("planner", "WARN", "fallback: x"),
              EventRecord("episode", "ERROR", "collision at t = 0.20 s"))}  # fmt: skip
    path = tmp_path / "plan.rrd"
    with EpisodeRecorder(path, _scenario(), robot_radius_m=0.25, flush_every_ticks=2) as recorder:
        for k in range(NUM_TICKS):
            tick = replace(_tick(k, rng), global_path_m=global_paths[k], obstacle_discs_m=discs if k != 2 else None,
                           events=events.get(k, ()))  # fmt: skip
            recorder.log_tick(tick)
        recorder.log_event("episode", "WARN", "episode ends: interrupted")
    with pytest.raises(RuntimeError):
        recorder.log_event("episode", "INFO", "too late")
    summary = recording_summary(path)
    assert summary["entities"]["world/plan/global"]["rows"] == 2
    assert summary["entities"]["world/plan/obstacle_discs"]["rows"] == NUM_TICKS
    glob = _column(path, "world/plan/global", "LineStrips3D:strips")
    assert sorted(glob) == [0, 3]
    np.testing.assert_allclose(_xy_rows(glob[3])[0], second, atol=1e-6)
    outlines = _column(path, "world/plan/obstacle_discs", "LineStrips3D:strips")
    assert len(outlines[0]) == 2 and outlines[2] == []
    np.testing.assert_allclose(_xy_rows(outlines[0])[1], circle_strip(np.array([7.0, 2.0]), 1.1), atol=1e-5)
    got = [(e["tick"], e["entity"], e["level"], e["text"]) for e in summary["events"] if e["entity"] != "events/tracks"]
    assert got == [
        (1, "events/planner", "INFO", "re-planned"),
        (2, "events/episode", "ERROR", "collision at t = 0.20 s"),
        (2, "events/planner", "WARN", "fallback: x"),
        (NUM_TICKS - 1, "events/episode", "WARN", "episode ends: interrupted"),
    ]
    assert [e["t_s"] for e in summary["events"] if e["entity"] == "events/episode"][0] == pytest.approx(0.2)
    # markers on the map where the robot was: a re-plan, then a fallback and the labelled collision, then the end
    planner = _column(path, "world/events/planner", "Points3D:positions")
    assert sorted(planner) == [1, 2] and len(planner[2]) == 2
    np.testing.assert_allclose(np.array(planner[2][1])[:2], _tick(2, rng).pose[:2], atol=1e-6)
    episode_labels = _column(path, "world/events/episode", "Points3D:labels")
    assert episode_labels[2] == ["collision 0.20 s"]
    assert episode_labels[NUM_TICKS - 1] == ["collision 0.20 s", "interrupted 0.40 s"]
    assert "TextLog" in summary["blueprint_views"]
    assert "collision at t = 0.20 s" in format_recording_summary(summary)


def test_view_opens_several_recordings_side_by_side(tmp_path, capsys, monkeypatch):
    """Two estimators on one scenario: two recordings with their own ids and names, opened in one viewer command."""
    from sim.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    rng = np.random.default_rng(0)
    paths = []
    for estimator in ("sdae", "ekf-fixed"):
        paths.append(tmp_path / estimator / "recording.rrd")
        with EpisodeRecorder(paths[-1], _scenario(), 0.25, estimator=estimator, planner="mpc") as recorder:
            recorder.log_tick(_tick(0, rng))
    summaries = [recording_summary(p) for p in paths]
    assert summaries[0]["recording_id"] != summaries[1]["recording_id"]
    assert [s["recording_name"] for s in summaries] == ["sdae | mpc | rec-test | seed 3",
                                                       "ekf-fixed | mpc | rec-test | seed 3"]  # fmt: skip
    assert main(["view", str(paths[0].parent), str(paths[1])]) == 0
    out = capsys.readouterr().out
    assert "sdae | mpc | rec-test | seed 3" in out and "ekf-fixed | mpc | rec-test | seed 3" in out
    assert f"rerun {paths[0]} {paths[1]}" in out


def test_ellipses_equal_the_einsum_form_bit_for_bit():
    """The written-out L u of covariance_ellipses is einsum's sum, signed zeros included."""
    rng = np.random.default_rng(5)
    means = rng.normal(size=(60, 2))
    means[::4] = -0.0
    a = rng.normal(size=(60, 2, 2))
    covs = a @ a.swapaxes(1, 2)
    covs[::3] = np.diag([0.04, 0.01])  # eigenvectors with exact (signed) zeros
    covs[1::7] = 0.0
    for min_axis in (0.0, MIN_ELLIPSE_SEMI_AXIS_M):
        got = covariance_ellipses(means, covs, min_semi_axis_m=min_axis)
        sym = 0.5 * (covs + covs.swapaxes(1, 2))
        vals, vecs = np.linalg.eigh(sym)
        semi = CHI2_95_2D_RADIUS * np.sqrt(np.clip(vals, 0.0, None))
        big = semi[:, -1]
        mag = np.where((big < min_axis) & (big > 0), min_axis / np.maximum(big, 1e-12), 1.0)
        unit = circle_strip(np.zeros(2), 1.0)
        expected = means[:, None, :] + np.einsum("kij,nj->kni", vecs * (semi * mag[:, None])[:, None, :], unit)
        np.testing.assert_array_equal(got.view(np.int64), expected.view(np.int64))


def test_clears_carry_the_tick_they_were_logged_at(recorded):
    """Direct logs (a recursive Clear of a deleted track) are stamped with their tick on both timelines."""
    path = recorded[0]
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/world/tracks/2" and not chunk.is_static:
            batch = chunk.to_record_batch()
            assert batch.column("tick").to_pylist() == [TRACK_2_LAST_TICK + 1]
            ns = batch.column("sim_time").cast("int64").to_pylist()
            assert ns == [round((TRACK_2_LAST_TICK + 1) * 0.1 * 1e9)]
            return
    raise AssertionError("no clear of track 2")


@pytest.mark.parametrize("kind", ["scalar", "text", "points", "strips"])
def test_buffered_columns_equal_the_archetypes_columns(kind):
    """The directly built component columns are those of ``rr.<Archetype>.columns(...).partition(rows)``."""
    import rerun as rr

    from sim.recording import _EntityColumns, _strips_array, _with_z

    buf = _EntityColumns(kind, z_m=0.02)
    rng = np.random.default_rng(2)
    rows = []
    for tick in range(5):
        if kind == "scalar":
            row = (float(rng.normal()),)
        elif kind == "text":
            row = (("INFO", f"entry {tick}"),)
        elif kind == "points":
            row = (rng.normal(size=(tick % 3, 2)),)
        else:
            lengths = np.array([2, 3][: tick % 3], dtype=np.int64)
            row = (rng.normal(size=(int(lengths.sum()), 2)), lengths)
        rows.append(row)
        buf.add(tick, 0.1 * tick, *row)
    if kind == "scalar":
        expected = rr.Scalars.columns(scalars=np.array([r[0] for r in rows]))
    elif kind == "text":
        expected = rr.TextLog.columns(level=[r[0][0] for r in rows], text=[r[0][1] for r in rows])
    elif kind == "points":
        points = np.concatenate([r[0] for r in rows])
        expected = rr.Points3D.columns(positions=_with_z(points, 0.02)).partition([len(r[0]) for r in rows])
    else:
        strips = _strips_array(np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]), 0.02)
        expected = rr.LineStrips3D.columns(strips=strips).partition([len(r[1]) for r in rows])
    got = buf._columns()
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert a.descriptor == b.descriptor
        assert a.as_arrow_array().equals(b.as_arrow_array())


@pytest.mark.parametrize("kind", ["ellipses", "circles"])
def test_shapes_drawn_at_the_flush_equal_the_strips_drawn_per_tick(kind):
    """Ellipses and circles buffered as parameters give, bit for bit, the strips of the same shapes drawn each tick."""
    from sim.recording import (
        MIN_ELLIPSE_SEMI_AXIS_M,
        _EntityColumns,
        _uniform_lengths,
        circle_strips,
        covariance_ellipses,
    )

    deferred, drawn = _EntityColumns(kind, z_m=0.02), _EntityColumns("strips", z_m=0.02)
    rng = np.random.default_rng(5)
    for tick in range(6):
        k = tick % 3  # rows of 0, 1 and 2 shapes
        centres = rng.normal(size=(k, 2))
        if kind == "ellipses":
            a = rng.normal(scale=0.3, size=(k, 2, 2))
            params = a @ a.swapaxes(1, 2) + 1e-4 * np.eye(2)
            if k:
                params[0] *= 1e-4  # one below the minimum drawn size
            shapes = covariance_ellipses(centres, params, min_semi_axis_m=MIN_ELLIPSE_SEMI_AXIS_M)
        else:
            params = rng.uniform(0.2, 0.5, size=k)
            shapes = circle_strips(centres, params)
        deferred.add(tick, 0.1 * tick, (centres, params))
        drawn.add(tick, 0.1 * tick, shapes.reshape(-1, 2), _uniform_lengths(k, shapes.shape[1]))
    for a, b in zip(deferred._columns(), drawn._columns(), strict=True):
        assert a.descriptor == b.descriptor
        assert a.as_arrow_array().equals(b.as_arrow_array())
