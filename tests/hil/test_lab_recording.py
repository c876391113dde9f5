"""The lab's own rosbag2 MCAP recording as a mocap source, through the QTM emulator.

A real Qualisys recording (CogniPilot cubs2, /cub1/pose PoseStamped at ~100 Hz,
first 30 s, see ../shared/recordings/README.txt next to the checkout) is streamed with its
recorded timing and dropouts through hil.emulators.qtm_server.QtmServer into the real
companion process (``python -m companion`` in lockstep: its qtm-rt client and estimator);
the report comes from its telemetry and flight log.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("qtm_rt")
pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is needed to decode CDR PoseStamped")

from companion.estimator import heading_from_rotation  # noqa: E402
from hil.replay_lab import replay_file  # noqa: E402
from safetaxi.paths import SOURCE_ROOT  # noqa: E402
from hil.rosbag_source import body_from_topic, quaternion_to_matrix, read_rosbag_poses  # noqa: E402

RECORDINGS = SOURCE_ROOT.parent / "shared" / "recordings"  # ../shared/recordings, beside the checkout
MCAP = RECORDINGS / "cubs2_cub_stabilize_2025_11_13_flight_first30s.mcap"
NPZ = RECORDINGS / "cubs2_cub_stabilize_2025_11_13_flight_first30s.npz"

needs_recording = pytest.mark.skipif(
    not MCAP.is_file(), reason=f"lab recording not available: {MCAP} is absent")


# ---------------------------------------------------------------- pure helpers
def test_body_from_topic():
    assert body_from_topic("/cub1/pose") == "cub1"
    assert body_from_topic("/lab/cub2/pose") == "lab/cub2"
    assert body_from_topic("/tracker") == "tracker"
    with pytest.raises(ValueError):
        body_from_topic("/")


def test_quaternion_to_matrix():
    psi = 0.7
    r = quaternion_to_matrix(0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2))  # xyzw, scalar last
    assert r == pytest.approx(np.array([[math.cos(psi), -math.sin(psi), 0],
                                        [math.sin(psi), math.cos(psi), 0], [0, 0, 1]]))
    assert heading_from_rotation(r) == pytest.approx(psi)
    q = np.array([0.1, -0.2, 0.3, 0.9]) * 3.0  # not unit: normalised
    r = quaternion_to_matrix(*q)
    assert r @ r.T == pytest.approx(np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    assert quaternion_to_matrix(0, 0, 0, 0) is None
    assert quaternion_to_matrix(math.nan, 0, 0, 1) is None


# ---------------------------------------------------------------- the recording
@pytest.fixture(scope="module")
def rec():
    if not MCAP.is_file():
        pytest.skip(f"lab recording not available: {MCAP} is absent")
    return read_rosbag_poses(MCAP)


@pytest.fixture(scope="module")
def report():
    if not MCAP.is_file():
        pytest.skip(f"lab recording not available: {MCAP} is absent")
    return replay_file(str(MCAP))


@needs_recording
def test_reads_pose_topic_with_log_times(rec):
    assert rec.bodies == ["cub1"] and rec.topics == {"/cub1/pose": "cub1"}
    assert len(rec.samples) == 2931  # the joy_serial_status topic is not a pose
    assert {s.frame_id for s in rec.samples} == {"qualisys"}
    assert rec.samples[0].log_time_ns == 1763073169920749554
    assert rec.duration_s == pytest.approx(29.99, abs=0.01)
    # the recorded dropouts are preserved (log times, not resampled)
    long_gaps = rec.gaps("cub1", 0.1)
    assert [round(t, 2) for t, _ in long_gaps] == [2.22, 2.75]
    assert [round(g, 3) for _, g in long_gaps] == [0.159, 0.168]
    frames = rec.frames()
    assert len(frames) == 2931
    fns = [f.frame_number for f in frames]
    assert all(b > a for a, b in zip(fns, fns[1:]))
    assert fns[-1] - fns[0] > len(fns)  # dropouts show as frame-number jumps, like QTM
    assert frames[0].timestamp_us == 0
    assert all(f.poses["cub1"] is not None for f in frames)


@needs_recording
def test_matches_the_npz_export(rec):
    if not NPZ.is_file():
        pytest.skip(f"{NPZ} is absent")
    d = np.load(NPZ)
    assert np.array_equal([s.log_time_ns for s in rec.samples], d["pose_log_time_ns"])
    pos_mm = np.array([s.position_mm for s in rec.samples])
    assert pos_mm == pytest.approx(d["pose_position_xyz_m"] * 1000.0, abs=1e-6)
    for i in (0, 1000, 2930):
        x, y, z, w = d["pose_orientation_xyzw"][i]
        assert rec.samples[i].rotation == pytest.approx(quaternion_to_matrix(x, y, z, w))
    stamps = d["pose_header_stamp_sec"].astype(np.int64) * 10**9 + d["pose_header_stamp_nanosec"]
    assert np.array_equal([s.stamp_ns for s in rec.samples], stamps)


@needs_recording
def test_replay_through_emulator_is_finite_and_complete(report):
    assert report.frames_published == 2931
    assert report.frames_sent == report.frames_published
    assert report.frames_received == report.frames_published
    assert report.frame_numbers_in_order
    assert report.samples_accepted == 2931 and report.samples_rejected == 0
    assert report.callback_errors == 0
    # no NaN ever left the estimator: every 10 ms tick's telemetry and /status checked
    assert report.outputs_checked > report.frames_published
    assert report.nonfinite_outputs == 0
    assert np.all(np.isfinite(report.trace))
    assert report.resets == 0  # no gap reaches reset_gap_s (1 s)


@needs_recording
def test_replay_detects_the_dropouts(report):
    assert report.dropouts >= 2
    assert report.longest_gap_s == pytest.approx(0.168, abs=0.02)
    # seen live by the companion as a stale estimate, at the recorded times
    episodes = report.live_stale_episodes
    assert [round(t, 1) for t, _ in episodes] == [2.2, 2.8]
    assert episodes[0][0] == pytest.approx(2.22, abs=0.02)
    assert episodes[1][0] == pytest.approx(2.75, abs=0.02)
    assert [age for _, age in episodes] == pytest.approx([0.159, 0.168], abs=0.015)
    assert report.max_age_s < 0.2


@needs_recording
def test_replay_estimates_the_recorded_speed(report):
    # README: horizontal speed p1/p50/p99 = 3.6/4.6/6.5 m/s
    assert report.rec_speed_p50 == pytest.approx(4.6, abs=0.15)
    assert report.est_speed_p50 == pytest.approx(4.6, abs=0.25)
    assert report.est_speed_p50 == pytest.approx(report.rec_speed_p50, abs=0.1)
    # forward speed (velocity on the heading) agrees too: the quaternion/heading chain is right
    assert report.est_forward_speed_p50 == pytest.approx(report.est_speed_p50, abs=0.2)
    # sample by sample against the recording's speed over 0.1 s baselines
    assert report.speed_err_median < 0.1
    assert report.speed_err_p95 < 0.3


@needs_recording
def test_heading_and_position_survive_the_qtm_wire(rec, report):
    last = rec.samples[-1]
    t, px, py, theta, *_ = report.trace[-1]
    assert t == pytest.approx(rec.duration_s, abs=1e-6)
    assert (px, py) == pytest.approx(tuple(last.position_mm[:2] / 1000.0), abs=0.02)
    d = (theta - heading_from_rotation(last.rotation) + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 0.1
