"""Scoring a bag: pairs by stamp, heading errors wrapped across +-pi, landmarks by id."""
import math

import numpy as np
import pytest

from bcmhe_ros.bag.evaluate import evaluate_bag
from bcmhe_ros.bag.mcap_io import McapWriter
from bcmhe_ros.core.estimate import TickEstimate
from bcmhe_ros.core.measurements import PoseTruth
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros import topics


def estimate(k, pose, landmarks):
    ids = np.array(sorted(landmarks), dtype=np.int64)
    return TickEstimate.of_arrays(k=k, stamp_ns=k * 100_000_000, pose=np.array(pose, float),
                        pose_covariance=np.eye(3) * 1e-4, landmark_ids=ids,
                        landmarks=np.array([landmarks[j] for j in ids], float),
                        landmark_covariances=np.broadcast_to(np.eye(2) * 1e-3,
                                                             (ids.size, 2, 2)).copy(),
                        seen_ids=ids, new_ids=ids)


@pytest.mark.parametrize('est_yaw, true_yaw', [(math.pi - 0.01, -math.pi + 0.01),
                                               (-math.pi + 0.005, math.pi - 0.015),
                                               (0.01, -0.01)])
def test_heading_error_is_wrapped_across_pi(tmp_path, est_yaw, true_yaw):
    path = tmp_path / 'b.mcap'
    truth_map = {3: (1.0, 2.0), 4: (-1.0, 0.5)}
    with McapWriter(path) as w:
        for t in (topics.ESTIMATE_POSE, topics.ESTIMATE_LANDMARKS, topics.GROUND_TRUTH_POSE,
                  topics.GROUND_TRUTH_LANDMARKS):
            w.add_topic(t.name, t.type, t.qos)
        e = estimate(1, [0.3, 0.4, est_yaw], {3: (1.1, 2.0), 4: (-1.0, 0.2)})
        w.write(topics.ESTIMATE_POSE.name, conv.estimate_to_pose_msg(e), e.stamp_ns)
        w.write(topics.ESTIMATE_LANDMARKS.name, conv.landmark_markers(e), e.stamp_ns)
        w.write(topics.GROUND_TRUTH_POSE.name,
                conv.truth_to_msg(PoseTruth(e.stamp_ns, np.array([0.0, 0.0, true_yaw]))),
                e.stamp_ns)
        w.write(topics.GROUND_TRUTH_LANDMARKS.name,
                conv.landmarks_to_cloud(0, list(truth_map), list(truth_map.values())), 0)
    r = evaluate_bag(path)
    assert r['paired_ticks'] == 1
    assert r['final_position_error_m'] == pytest.approx(0.5, abs=1e-12)
    assert r['final_heading_error_rad'] == pytest.approx(0.02, abs=1e-9)
    assert r['final_landmark_error_m'] == pytest.approx((0.1 + 0.3) / 2, abs=1e-12)
