"""A CoACD worker that dies (a crash inside the native library) must not take the whole export down."""

import os

import numpy as np
import trimesh

from exporters import convex
from exporters.settings import ConvexSettings


_REAL = convex._decompose_uncached
_BAD_VERTEX_COUNT = 8  # the box below: its worker dies every time; the L-shape decomposes normally


def _crashing(vertices, faces, settings):  # module level: the pool pickles it by name
    if len(vertices) == _BAD_VERTEX_COUNT:
        os._exit(11)  # what a segfault in the native code looks like to the pool
    return _REAL(vertices, faces, settings)


def test_crashed_worker_is_isolated_and_reported(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("IAAO_TWIN_CACHE", str(tmp_path))
    monkeypatch.setattr(convex, "_decompose_uncached", _crashing)
    box = trimesh.creation.box((0.2, 0.1, 0.3))
    ell = trimesh.util.concatenate([trimesh.creation.box((0.4, 0.1, 0.1)),
                                    trimesh.creation.box((0.1, 0.1, 0.4), trimesh.transformations.translation_matrix((0.15, 0, 0.25)))])
    hulls, stats = convex.decompose_meshes([box, ell], ConvexSettings(max_hulls=4), jobs=2, progress=False)
    assert stats.n_fallback == 1 and "crashed on mesh 0" in capsys.readouterr().err
    np.testing.assert_allclose(hulls[0][0].bounds, box.bounds, atol=1e-9)  # convex hull of the box
    assert len(hulls[1]) >= 2  # the L-shape really went through the decomposition
