"""The estimator's last line of defence: a tick that raises or ends non-finite is undone.

Inputs are validated before they reach the estimator (``core.tick_assembler``: finite values,
plausible bearing norms, a per-frame point cap), so a poisoned state should not arise; if one
does anyway, ``BcdMhe`` (``core.estimator``) restores the state from before the tick and runs
the tick again without its bearings (the odometry still moves the pose); if that fails too,
the state stays restored and the tick is skipped (``EstimatorFault``).

The snapshot is taken before every tick, so it must be cheap. For the anchored MHE it holds
only what a tick can change: the window's record list (records before the newest are never
modified), the map and conditional rows of the landmarks the tick can touch (those of the
window and of the new frame) and the row counts (rows a tick adds are dropped on restore),
the warm-start dict and the tick counter: O(window landmarks), not O(map). Other engines
(the paper's profiles, the batch MHE, whose window records are never modified after they are
pushed) keep their window's record list, a copy of the map's rows and shallow copies of their
other state; their helpers (models, compiled functions, settings) are not copied. Of the map,
an engine with ``changed_rows(ids)`` (Algorithm 1) has only those rows copied, O(window
landmarks); the others all rows, O(map). Attributes named in the engine's ``GUARD_SCRATCH``
(scratch arrays that are the same before and after every tick) are not copied. This module
never imports rclpy.
"""
from __future__ import annotations

import copy
from collections import deque

import numpy as np

from .anchored_mhe import AnchoredMhe
from .estimate import TickEstimate
from .landmark_map import LandmarkMap

_STATE_TYPES = (deque, dict, list, np.ndarray, LandmarkMap, TickEstimate, int, float,
                type(None))


class EstimatorFault(RuntimeError):
    """A tick failed twice (with and without its bearings); the estimator state is as before."""


def estimate_is_sound(est: TickEstimate) -> bool:
    """Finite estimate with a symmetric positive definite pose covariance and 2x2 landmark
    covariances with positive diagonal and determinant. Of the map only the rows published
    anew with this estimate are checked (``MapSnapshot.fresh``): the others are those of an
    estimate checked before, unchanged."""
    means, C = est.map.gather(est.map.fresh)
    arrays = (est.pose, est.pose_covariance, means, C)
    if not all(np.all(np.isfinite(a)) for a in arrays):
        return False
    try:
        np.linalg.cholesky(0.5 * (est.pose_covariance + est.pose_covariance.T))
    except np.linalg.LinAlgError:
        return False
    if C.size:
        det = C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] * C[:, 1, 0]
        if not (np.all(C[:, 0, 0] > 0) and np.all(det > 0)):
            return False
    return True


def snapshot(engine, ids) -> tuple:
    """The state a tick of ``engine`` with the frame ``ids`` can change."""
    if isinstance(engine, AnchoredMhe):
        window = list(engine.window)
        parts = [r.rows for r in window] + [engine.map.known_rows(ids)]
        rows = engine.map.union(parts)
        return ('anchored', window, engine.map.snapshot(rows), engine.attachments.snapshot(rows),
                dict(engine._warm), engine._last, engine.k)
    state = {}
    scratch = getattr(engine, 'GUARD_SCRATCH', ())
    for name, value in vars(engine).items():
        if name in scratch:
            continue
        if hasattr(value, '_records'):                    # core.window.Window
            state[name] = ('window', list(value._records))
        elif isinstance(value, LandmarkMap):
            rows = engine.changed_rows(ids) if hasattr(engine, 'changed_rows') \
                else np.arange(len(value))
            state[name] = ('map', value.snapshot(rows))
        elif isinstance(value, (dict, list, deque)):
            state[name] = ('value', copy.copy(value))
        elif isinstance(value, np.ndarray):
            state[name] = ('value', value.copy())
        elif isinstance(value, _STATE_TYPES):
            state[name] = ('value', value)
    return ('generic', state)


def restore(engine, snap: tuple):
    """Put ``engine`` back to the state of ``snap`` (taken by :func:`snapshot`)."""
    if snap[0] == 'anchored':
        _, window, map_snap, att_snap, warm, last, k = snap
        engine.window.clear()
        engine.window.extend(window)
        engine.map.restore(map_snap)
        engine.attachments.restore(att_snap)
        engine._warm, engine._last, engine.k = warm, last, k
        return
    for name, (kind, value) in snap[1].items():
        if kind == 'window':
            records = getattr(engine, name)._records
            records.clear()
            records.extend(value)
        elif kind == 'map':
            getattr(engine, name).restore(value)
        else:
            setattr(engine, name, copy.copy(value))
