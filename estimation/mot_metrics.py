"""Multi-target tracking scores: CLEAR MOT (MOTA, MOTP), IDF1, switches, fragments, false and duplicate tracks, OSPA.

Input is one :class:`MotFrame` per time step (true obstacles and the tracker's tracks, ids and centres in metres);
:func:`mot_metrics` returns a dict of JSON-friendly numbers. Definitions (Bernardin and Stiefelhagen 2008, "Evaluating
multiple object tracking performance: the CLEAR MOT metrics"; Ristani et al. 2016 for IDF1; Schuhmacher et al. 2008
for OSPA), with the conventions of py-motmetrics:

* a track and an obstacle can be matched only within ``gate_m``; at every frame each obstacle's last match is kept
  first where both are present and still within the gate (CLEAR MOT's continuity rule, as py-motmetrics has it);
  the rest are matched by the Hungarian algorithm (most matches first, then the smallest total distance);
* MOTA = 1 - (misses + false positives + ID switches) / obstacle-ticks; MOTP = mean distance of the matches [m];
* an ID switch: an obstacle matched to a different track than at its last match;
* a fragmentation: a tracked obstacle becomes untracked and is tracked again later (a gap in its coverage);
* IDF1 = 2 IDTP / (obstacle-ticks + track-ticks), IDTP from the one-to-one obstacle-track assignment over the whole
  episode that maximises the frames they are within the gate of each other;
* a false track: a track id never matched to any obstacle in its life (a ghost);
* a duplicate: an unmatched track within the gate of an obstacle that is matched to another track (a second track
  on one obstacle); ``duplicate_ratio`` = duplicate track-ticks / obstacle-ticks;
* OSPA (cut-off ``ospa_cutoff_m``, order ``ospa_order``): per frame
  d = ((min over assignments of sum min(d_ij, c)^p + c^p |n - m|) / max(n, m))^(1/p), 0 when both sets are empty;
  the mean over frames is reported.

Obstacles can be marked as not counted at a frame (``truth_counted``: out of the sensor's range): they take part
in the matching, but neither their misses nor the tracks matched to them count (MOTChallenge's distractor rule).

Why hand-written: py-motmetrics 1.4.0 (its last release, 2023) installs and its point-distance path runs with
NumPy 2, but its ``iou_matrix`` still calls ``np.asfarray`` (removed in NumPy 2) and it needs pandas; TrackEval 1.3.0
is built around dataset files and pulls in OpenCV and pycocotools. Neither counts duplicate tracks or OSPA. The
scores here were checked against py-motmetrics 1.4.0 on random sequences (identical MOTA, MOTP, switches,
fragmentations, IDF1); ``tests/test_mot_metrics.py`` holds hand-computed cases.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

DEFAULT_GATE_M = 1.0  # a track and an obstacle further apart than this are never matched [m]
OSPA_CUTOFF_M = 1.0  # OSPA cut-off c: the cost of a missed or false element [m]
OSPA_ORDER = 2  # OSPA order p
MOSTLY_TRACKED_FRACTION = 0.8  # an obstacle tracked in at least this fraction of its counted frames is "mostly tracked"
MOSTLY_LOST_FRACTION = 0.2  # ... in at most this fraction: "mostly lost"
_UNMATCHABLE = 1e9  # Hungarian cost of a pair outside the gate: any number of valid pairs beats one invalid pair


@dataclass(frozen=True)
class MotFrame:
    """True obstacles and tracks at one time step.

    Attributes:
        truth_ids: (N,) obstacle ids.
        truth_xy_m: (N, 2) true obstacle centres [m].
        track_ids: (M,) track ids.
        track_xy_m: (M, 2) estimated centres [m].
        truth_counted: (N,) bool, False for an obstacle that is not scored at this frame (out of sensing range);
            ``None``: all are scored.
    """

    truth_ids: np.ndarray
    truth_xy_m: np.ndarray
    track_ids: np.ndarray
    track_xy_m: np.ndarray
    truth_counted: np.ndarray | None = None


def pairwise_distances(a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
    """(N, M) Euclidean distances between the rows of ``a_xy`` (N, 2) and ``b_xy`` (M, 2) [m]."""
    a = np.asarray(a_xy, dtype=float).reshape(-1, 2)
    b = np.asarray(b_xy, dtype=float).reshape(-1, 2)
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)


def gated_assignment(dist_m: np.ndarray, gate_m: float) -> list[tuple[int, int]]:
    """One-to-one pairs (row, col) within ``gate_m``: the most pairs possible, then the smallest total distance."""
    if dist_m.size == 0:
        return []
    cost = np.where(dist_m <= gate_m, dist_m, _UNMATCHABLE)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if dist_m[r, c] <= gate_m]


def match_frame(
    truth_ids: np.ndarray, track_ids: np.ndarray, dist_m: np.ndarray, previous: dict[int, int], gate_m: float
) -> list[tuple[int, int]]:
    """CLEAR MOT matching of one frame: (truth index, track index) pairs.

    Pairs of ``previous`` (obstacle id -> the track it was last matched to) that are both present and still within
    ``gate_m`` are kept; the remaining obstacles and tracks are matched by :func:`gated_assignment`.
    """
    col_of = {int(h): j for j, h in enumerate(track_ids)}
    kept: list[tuple[int, int]] = []
    for i, oid in enumerate(truth_ids):
        j = col_of.get(previous.get(int(oid), -1))
        if j is not None and dist_m[i, j] <= gate_m:
            kept.append((i, j))
            del col_of[int(track_ids[j])]  # a track continues at most one obstacle
    # the indices left, in order (np.setdiff1d's result; it costs ~40 us per call on these few-element arrays)
    kept_rows, kept_cols = {i for i, _ in kept}, {j for _, j in kept}
    free_rows = np.array([i for i in range(len(truth_ids)) if i not in kept_rows], dtype=int)
    free_cols = np.array([j for j in range(len(track_ids)) if j not in kept_cols], dtype=int)
    fresh = gated_assignment(dist_m[np.ix_(free_rows, free_cols)], gate_m)
    return kept + [(int(free_rows[r]), int(free_cols[c])) for r, c in fresh]


def ospa_distance(
    truth_xy_m: np.ndarray, track_xy_m: np.ndarray, cutoff_m: float = OSPA_CUTOFF_M, order: int = OSPA_ORDER
) -> float:
    """OSPA distance between two point sets [m] (0 when both are empty, ``cutoff_m`` when exactly one is)."""
    d = np.minimum(pairwise_distances(truth_xy_m, track_xy_m), cutoff_m)
    m, n = d.shape
    if m == 0 and n == 0:
        return 0.0
    if m == 0 or n == 0:
        return float(cutoff_m)
    rows, cols = linear_sum_assignment(d**order)
    total = float(np.sum(d[rows, cols] ** order)) + cutoff_m**order * abs(n - m)
    return float((total / max(m, n)) ** (1.0 / order))


def count_fragmentations(states: list[bool]) -> int:
    """Gaps in one obstacle's coverage: tracked -> untracked transitions followed by tracked again.

    ``states`` is the obstacle's tracked flag over its counted frames, in time order.
    """
    s = np.asarray(states, dtype=bool)
    if not s.any():
        return 0
    tracked = np.flatnonzero(s)
    span = s[tracked[0] : tracked[-1] + 1]
    return int(np.count_nonzero(span[:-1] & ~span[1:]))


def identity_true_positives(pair_frames: dict[tuple[int, int], int]) -> int:
    """IDTP: the most frames covered by a one-to-one obstacle-track assignment over the whole sequence.

    ``pair_frames[(obstacle id, track id)]`` counts the (counted) frames where the two were within the gate.
    """
    if not pair_frames:
        return 0
    oids = sorted({o for o, _ in pair_frames})
    hids = sorted({h for _, h in pair_frames})
    row, col = {o: i for i, o in enumerate(oids)}, {h: j for j, h in enumerate(hids)}
    overlap = np.zeros((len(oids), len(hids)))
    for (o, h), n in pair_frames.items():
        overlap[row[o], col[h]] = n
    rows, cols = linear_sum_assignment(-overlap)
    return int(overlap[rows, cols].sum())


@dataclass
class _Tally:
    """Running counts over the frames."""

    last_match: dict[int, int] = field(default_factory=dict)  # obstacle id -> track id at its last match, ever
    tracked: dict[int, list[bool]] = field(default_factory=lambda: defaultdict(list))  # per counted frame
    pair_frames: dict[tuple[int, int], int] = field(default_factory=lambda: defaultdict(int))
    seen_tracks: set[int] = field(default_factory=set)
    matched_tracks: set[int] = field(default_factory=set)
    duplicate_tracks: set[int] = field(default_factory=set)
    distances_m: list[float] = field(default_factory=list)
    ospa_m: list[float] = field(default_factory=list)
    truth: int = 0
    tracks: int = 0  # track-ticks that count (not matched to an obstacle out of range)
    misses: int = 0
    false_positives: int = 0
    switches: int = 0
    duplicates: int = 0


def _frame_arrays(frame: MotFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    oids = np.asarray(frame.truth_ids, dtype=int).reshape(-1)
    hids = np.asarray(frame.track_ids, dtype=int).reshape(-1)
    oxy = np.asarray(frame.truth_xy_m, dtype=float).reshape(-1, 2)
    hxy = np.asarray(frame.track_xy_m, dtype=float).reshape(-1, 2)
    counted = np.ones(len(oids), dtype=bool) if frame.truth_counted is None else np.asarray(frame.truth_counted, bool)
    return oids, oxy, hids, hxy, counted


def _score_matches(tally: _Tally, oids, hids, dist, counted, pairs) -> np.ndarray:
    """Count the matches, switches and per-obstacle coverage of one frame; return the tracks that do not count."""
    dropped = np.zeros(len(hids), dtype=bool)  # tracks matched to an obstacle that is not scored
    matched_rows = np.zeros(len(oids), dtype=bool)
    for i, j in pairs:
        o, h = int(oids[i]), int(hids[j])
        matched_rows[i] = True
        tally.matched_tracks.add(h)
        if not counted[i]:
            dropped[j] = True
        else:
            tally.distances_m.append(float(dist[i, j]))
            tally.switches += int(o in tally.last_match and tally.last_match[o] != h)
        tally.last_match[o] = h
    for i in np.flatnonzero(counted):
        tally.tracked[int(oids[i])].append(bool(matched_rows[i]))
    tally.misses += int(np.count_nonzero(counted & ~matched_rows))
    return dropped


def _score_unmatched(tally: _Tally, oids, hids, dist, counted, pairs, dropped, gate_m) -> None:
    """False positives, duplicates (unmatched tracks near a matched obstacle) and identity overlaps of one frame."""
    matched_cols = {j for _, j in pairs}
    matched_counted_rows = np.zeros(len(oids), dtype=bool)
    matched_counted_rows[[i for i, _ in pairs]] = True
    matched_counted_rows &= counted
    for j in range(len(hids)):
        if j in matched_cols:
            continue
        tally.false_positives += 1
        if np.any(matched_counted_rows & (dist[:, j] <= gate_m)):
            tally.duplicates += 1
            tally.duplicate_tracks.add(int(hids[j]))
    for i, j in zip(*np.nonzero(dist <= gate_m), strict=True):
        if counted[i] and not dropped[j]:
            tally.pair_frames[(int(oids[i]), int(hids[j]))] += 1
    tally.tracks += int(np.count_nonzero(~dropped))


def _summary(tally: _Tally, num_frames: int) -> dict[str, Any]:
    """The scores of a finished tally."""
    n_truth = tally.truth
    idtp = identity_true_positives(tally.pair_frames)
    coverage = [np.mean(s) for s in tally.tracked.values() if s]
    nan = float("nan")
    return {
        "frames": num_frames,
        "obstacles": len(tally.tracked),
        "obstacle_ticks": n_truth,
        "tracks": len(tally.seen_tracks),
        "matches": len(tally.distances_m),
        "misses": tally.misses,
        "false_positives": tally.false_positives,
        "id_switches": tally.switches,
        "fragmentations": int(sum(count_fragmentations(s) for s in tally.tracked.values())),
        "mota": 1.0 - (tally.misses + tally.false_positives + tally.switches) / n_truth if n_truth else nan,
        "motp_m": float(np.mean(tally.distances_m)) if tally.distances_m else nan,
        "idf1": 2.0 * idtp / (n_truth + tally.tracks) if n_truth + tally.tracks else nan,
        "false_tracks": len(tally.seen_tracks - tally.matched_tracks),
        "duplicate_track_ticks": tally.duplicates,
        "duplicate_tracks": len(tally.duplicate_tracks),
        "duplicate_ratio": tally.duplicates / n_truth if n_truth else nan,
        "mostly_tracked": int(sum(c >= MOSTLY_TRACKED_FRACTION for c in coverage)),
        "mostly_lost": int(sum(c <= MOSTLY_LOST_FRACTION for c in coverage)),
        "ospa_m": float(np.mean(tally.ospa_m)) if tally.ospa_m else nan,
    }


def mot_metrics(
    frames: list[MotFrame],
    gate_m: float = DEFAULT_GATE_M,
    ospa_cutoff_m: float = OSPA_CUTOFF_M,
    ospa_order: int = OSPA_ORDER,
) -> dict[str, Any]:
    """CLEAR MOT, identity, duplicate and OSPA scores of a sequence of frames (see the module docstring).

    Returns:
        ``frames``, ``obstacles`` (scored obstacle ids), ``obstacle_ticks`` (scored obstacle-frames), ``tracks``
        (distinct track ids), ``matches``, ``misses``, ``false_positives``, ``id_switches``, ``fragmentations``,
        ``mota``, ``motp_m``, ``idf1``, ``false_tracks``, ``duplicate_track_ticks``, ``duplicate_tracks``,
        ``duplicate_ratio``, ``mostly_tracked``, ``mostly_lost``, ``ospa_m`` (NaN where undefined: no scored
        obstacle, no match).
    """
    tally = _Tally()
    for frame in frames:
        oids, oxy, hids, hxy, counted = _frame_arrays(frame)
        dist = pairwise_distances(oxy, hxy)
        pairs = match_frame(oids, hids, dist, tally.last_match, gate_m)
        tally.seen_tracks.update(int(h) for h in hids)
        tally.truth += int(np.count_nonzero(counted))
        dropped = _score_matches(tally, oids, hids, dist, counted, pairs)
        _score_unmatched(tally, oids, hids, dist, counted, pairs, dropped, gate_m)
        tally.ospa_m.append(ospa_distance(oxy[counted], hxy[~dropped], ospa_cutoff_m, ospa_order))
    return _summary(tally, len(frames))
