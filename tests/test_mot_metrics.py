"""Multi-target tracking scores against hand-computed answers (CLEAR MOT, IDF1, duplicates, OSPA)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimation.mot_metrics import (
    MotFrame,
    count_fragmentations,
    gated_assignment,
    mot_metrics,
    ospa_distance,
)

T = 10
ORIGIN = np.array([[0.0, 0.0]])


def _frame(truth: dict[int, tuple[float, float]], tracks: dict[int, tuple[float, float]], counted=None) -> MotFrame:
    return MotFrame(
        truth_ids=np.array(list(truth), dtype=int),
        truth_xy_m=np.array(list(truth.values()), dtype=float).reshape(-1, 2),
        track_ids=np.array(list(tracks), dtype=int),
        track_xy_m=np.array(list(tracks.values()), dtype=float).reshape(-1, 2),
        truth_counted=None if counted is None else np.array(counted, dtype=bool),
    )


def test_perfect_tracking():
    frames = [_frame({0: (t, 0.0), 1: (0.0, 5.0)}, {10: (t + 0.1, 0.0), 11: (0.0, 5.1)}) for t in range(T)]
    m = mot_metrics(frames)
    assert m["mota"] == pytest.approx(1.0) and m["idf1"] == pytest.approx(1.0)
    assert m["motp_m"] == pytest.approx(0.1) and m["ospa_m"] == pytest.approx(0.1)
    assert (m["id_switches"], m["fragmentations"], m["misses"], m["false_positives"]) == (0, 0, 0, 0)
    assert (m["obstacle_ticks"], m["tracks"], m["obstacles"], m["mostly_tracked"]) == (2 * T, 2, 2, 2)


def test_id_switch():
    """Track 1 follows the obstacle for 5 frames, then track 2 takes over: one switch, IDF1 = 2 * 5 / (10 + 10)."""
    frames = [_frame({0: (0.0, 0.0)}, {1 if t < 5 else 2: (0.2, 0.0)}) for t in range(T)]
    m = mot_metrics(frames)
    assert m["id_switches"] == 1
    assert m["mota"] == pytest.approx(1.0 - 1.0 / T)
    assert m["idf1"] == pytest.approx(0.5)
    assert m["false_tracks"] == 0 and m["duplicate_track_ticks"] == 0


def test_fragmentation_counts_gaps_not_the_tail():
    """Tracked 0-2, missed 3-4, tracked 5-7, missed 8-9: two misses inside the span make one fragmentation."""
    tracked = [True, True, True, False, False, True, True, True, False, False]
    frames = [_frame({0: (0.0, 0.0)}, {1: (0.1, 0.0)} if on else {}) for on in tracked]
    m = mot_metrics(frames)
    assert m["fragmentations"] == 1 and m["misses"] == 4 and m["id_switches"] == 0
    assert m["mota"] == pytest.approx(0.6)
    assert count_fragmentations([False, True, False, True, False, True]) == 2
    assert count_fragmentations([False, False]) == 0


def test_duplicate_track_on_one_obstacle():
    """A second track 0.4 m off the obstacle from frame 5: five duplicate ticks, one duplicate (and false) track."""
    frames = [_frame({0: (0.0, 0.0)}, {1: (0.1, 0.0)} | ({7: (0.4, 0.0)} if t >= 5 else {})) for t in range(T)]
    m = mot_metrics(frames)
    assert m["duplicate_track_ticks"] == 5 and m["duplicate_tracks"] == 1
    assert m["duplicate_ratio"] == pytest.approx(0.5)
    assert m["false_positives"] == 5 and m["id_switches"] == 0
    assert m["false_tracks"] == 1


def test_ghost_far_away_is_false_not_duplicate():
    frames = [_frame({0: (0.0, 0.0)}, {1: (0.1, 0.0), 9: (5.0, 5.0)}) for _ in range(T)]
    m = mot_metrics(frames)
    assert m["false_positives"] == T and m["duplicate_track_ticks"] == 0 and m["false_tracks"] == 1
    assert m["mota"] == pytest.approx(0.0)


def test_existing_match_is_kept_over_a_closer_newcomer():
    """CLEAR MOT's continuity: track 1 (0.5 m off, inside the gate) keeps the obstacle though track 2 is closer."""
    frames = [_frame({0: (0.0, 0.0)}, {1: (0.5, 0.0)} | ({2: (0.05, 0.0)} if t >= 3 else {})) for t in range(T)]
    m = mot_metrics(frames)
    assert m["id_switches"] == 0 and m["motp_m"] == pytest.approx(0.5)
    assert m["duplicate_track_ticks"] == T - 3


def test_track_leaving_the_gate_switches_on_reacquisition():
    """Track 1 drifts out of the 1 m gate (a miss and a false positive), track 2 picks the obstacle up: one switch."""
    offsets = [0.1, 0.1, 0.1, 1.5, 1.5]
    frames = [_frame({0: (0.0, 0.0)}, {1: (d, 0.0)}) for d in offsets]
    frames += [_frame({0: (0.0, 0.0)}, {2: (0.1, 0.0)}) for _ in range(3)]
    m = mot_metrics(frames)
    assert (m["misses"], m["false_positives"], m["id_switches"], m["fragmentations"]) == (2, 2, 1, 1)


def test_obstacle_out_of_range_is_not_scored():
    """An unscored obstacle is neither missed nor makes the track on it a false positive."""
    frames = [_frame({0: (0.0, 0.0), 1: (9.0, 9.0)}, {1: (0.1, 0.0), 5: (9.1, 9.0)}, counted=[True, False])]
    frames += [_frame({0: (0.0, 0.0), 1: (9.0, 9.0)}, {1: (0.1, 0.0)}, counted=[True, False])]
    m = mot_metrics(frames)
    assert (m["obstacle_ticks"], m["misses"], m["false_positives"], m["false_tracks"]) == (2, 0, 0, 0)
    assert m["mota"] == pytest.approx(1.0) and m["idf1"] == pytest.approx(1.0)
    assert m["ospa_m"] == pytest.approx(0.1)


def test_ospa_by_hand():
    truth, tracks = ORIGIN, np.array([[0.3, 0.0], [5.0, 5.0]])
    assert ospa_distance(truth, tracks, cutoff_m=1.0, order=2) == pytest.approx(math.sqrt((0.09 + 1.0) / 2))
    assert ospa_distance(truth, tracks, cutoff_m=1.0, order=1) == pytest.approx((0.3 + 1.0) / 2)
    assert ospa_distance(np.empty((0, 2)), np.empty((0, 2))) == 0.0
    assert ospa_distance(np.empty((0, 2)), tracks, cutoff_m=2.0) == 2.0


def test_gated_assignment_prefers_more_matches():
    """Rows 0 and 1 both near column 0; only row 1 can reach column 1: two matches beat one shorter one."""
    dist = np.array([[0.1, 3.0], [0.2, 0.9]])
    assert sorted(gated_assignment(dist, 1.0)) == [(0, 0), (1, 1)]
    assert gated_assignment(np.array([[2.0]]), 1.0) == []


def test_no_obstacles_gives_undefined_scores():
    m = mot_metrics([_frame({}, {}) for _ in range(3)])
    assert math.isnan(m["mota"]) and math.isnan(m["motp_m"]) and m["ospa_m"] == 0.0 and m["frames"] == 3


def test_episode_scores_leave_out_obstacles_beyond_the_sensor_range():
    """The episode's ``mot`` entry: obstacle b is 20 m away (beyond the 5 m range) and untracked: not a miss."""
    from estimation.interfaces import TrackEstimate
    from sim.episode import tracking_mot_metrics
    from sim.records import ScanRecord, TickRecord

    scan = ScanRecord(np.zeros(2), np.zeros(1), np.ones(1), np.ones(1, dtype=bool), 5.0)
    ticks = []
    for k in range(T):
        truth = np.array([[2.0 + 0.1 * k, 0.0], [20.0, 0.0]])
        track = TrackEstimate(4, truth[0] + [0.1, 0.0], np.zeros(2), np.eye(4) * 0.01)
        ticks.append(TickRecord(t_s=0.1 * k, pose=np.zeros(3), v_mps=0.0, omega_radps=0.0, goal_dist_m=1.0,
                                min_clearance_m=1.0, estimator_ms=0.0, planner_ms=0.0, obstacle_ids=np.array([0, 1]),
                                obstacle_names=("a", "b"), obstacle_xy_m=truth, obstacle_radii_m=np.array([0.3, 0.3]),
                                scan=scan, detections_m=np.empty((0, 2)), tracks=[track]))  # fmt: skip
    m = tracking_mot_metrics(ticks, max_range_m=5.0)
    assert (m["obstacle_ticks"], m["misses"], m["obstacles"]) == (T, 0, 1)
    assert m["mota"] == pytest.approx(1.0) and m["motp_m"] == pytest.approx(0.1)
    empty = tracking_mot_metrics(ticks[:1], max_range_m=0.1)  # nothing in range: undefined scores are None
    assert empty["mota"] is None and empty["motp_m"] is None
