"""``bearing_offset``: a camera yawed in the body frame. Its bearings, rotated back by the
offset in the ``TickAssembler`` (after the field-of-view gate, which is about the camera's
axis), give the estimate of an unrotated camera; ignoring the yaw costs accuracy."""
import dataclasses

import numpy as np

from bcmhe_ros.core.angles import rotate_bearings
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.eval.feed import feed_ticks
from sim_ros import Simulator, load_scenario

YAW = 0.05
"""[rad] the camera's yaw in the body frame (MRCLAM robot 4's bearings are off by ~0.014)."""


def ticks_and_config():
    cfg = load_scenario("circle", overrides={"duration": 20.0})
    return cfg, Simulator(cfg, seed=2).run()


def yawed(ticks, yaw):
    """The same ticks seen by a camera yawed by ``yaw``: its bearings are R(-yaw) y."""
    return [dataclasses.replace(t, bearings=dataclasses.replace(
        t.bearings, bearings=rotate_bearings(t.bearings.bearings, -yaw))) for t in ticks]


def run(ticks, settings):
    out = [(e.pose.copy(), tick.truth.pose) for tick, e in feed_ticks(ticks, settings)]
    est, truth = (np.array(x) for x in zip(*out))
    return est, float(np.sqrt(np.mean(np.sum((est[:, :2] - truth[:, :2]) ** 2, axis=1))))


def test_rotate_bearings_is_a_rotation():
    Y = np.array([[1.0, 0.0], [0.6, 0.8]])
    R = rotate_bearings(Y, 0.3)
    np.testing.assert_allclose(np.arctan2(R[:, 1], R[:, 0]), np.arctan2(Y[:, 1], Y[:, 0]) + 0.3)
    np.testing.assert_allclose(np.linalg.norm(R, axis=1), 1.0)
    assert rotate_bearings(Y, 0.0) is not None and np.array_equal(rotate_bearings(Y, 0.0), Y)


def test_offset_undoes_the_camera_yaw():
    cfg, ticks = ticks_and_config()
    base = settings_for_scenario(cfg)
    straight, err0 = run(ticks, base)
    turned = yawed(ticks, YAW)
    corrected, err1 = run(turned, base.replace(bearing_offset=YAW))
    ignored, err2 = run(turned, base)
    print(f"RMSE: camera straight {err0:.4f}, yawed + bearing_offset {err1:.4f}, "
          f"yawed without {err2:.4f} m")
    np.testing.assert_allclose(corrected, straight, atol=1e-7)    # the same up to rounding
    assert err2 > 2 * err0 and err2 > err0 + 0.01


def test_field_of_view_is_about_the_camera_axis():
    """A gate of 0.6 rad keeps the points within 0.6 rad of the camera's axis (its measured
    bearings), wherever the camera points: with the camera yawed by 0.5 rad, points up to
    1.1 rad off the body x axis are used."""
    cfg, ticks = ticks_and_config()
    ticks = ticks[:60]
    settings = settings_for_scenario(cfg).replace(bearing_max_angle=0.6, bearing_offset=0.5)
    beyond = 0
    for (tick, e), orig in zip(feed_ticks(yawed(ticks, 0.5), settings), ticks):
        Y = tick.bearings.bearings
        inside = tick.bearings.ids[np.abs(np.arctan2(Y[:, 1], Y[:, 0])) <= 0.6]
        assert set(e.seen_ids.tolist()) == set(inside.tolist())
        B = orig.bearings.bearings
        body = dict(zip(orig.bearings.ids.tolist(), np.arctan2(B[:, 1], B[:, 0])))
        beyond += sum(body[j] > 0.6 for j in e.seen_ids.tolist())
    assert beyond > 0
