"""The core's batched paths agree with their one-body forms (the pipeline picks by body count)."""

from __future__ import annotations

import numpy as np

from edge.core import correct, frame, topology


def test_body_axes_batch_beyond_one_by_one_agrees_with_each_body() -> None:
    topo = topology.get()
    rng = np.random.default_rng(7)
    K = correct.ONE_BY_ONE + 3  # past the body-by-body path: the vectorised one
    xyz = rng.normal(scale=0.3, size=(K, topo.n_joints, 3))
    st = np.full((K, topo.n_joints), frame.T, np.int8)
    _, _, left, right = topo.frame_joints
    st[1, left] = frame.I  # one hip hidden
    st[2, right] = frame.N
    st[3, [left, right]] = frame.N  # both: the previous frame stands
    hip_dir = rng.normal(size=(K, 2, 3))
    hip_dir /= np.linalg.norm(hip_dir, axis=-1, keepdims=True)
    known = rng.random((K, 2)) > 0.3
    prev = np.broadcast_to(np.eye(3), (K, 3, 3)).copy()
    batch = correct.body_axes(xyz, st, hip_dir, known, prev, topo)
    for k in range(K):
        one = correct.body_axes_one(xyz[k], st[k], hip_dir[k], known[k], prev[k:k + 1], topo)
        np.testing.assert_allclose(batch[k], one[0], atol=1e-12)
    np.testing.assert_array_equal(batch[3], np.eye(3))
    # and the few-body path is the one-body form, body by body, exactly
    few = correct.body_axes(xyz[:3], st[:3], hip_dir[:3], known[:3], prev[:3], topo)
    np.testing.assert_array_equal(few, np.concatenate(
        [correct.body_axes_one(xyz[k], st[k], hip_dir[k], known[k], prev[k:k + 1], topo)
         for k in range(3)]))
