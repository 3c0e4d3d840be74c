"""The closed-manifold check decides by manifold3d's status enum itself, so a release that
renames the enum's text (manifold3d 4.0: "No error") cannot turn every mesh into a failure."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from shapegen_data.geometry.validate import (InvalidMesh, manifold_report,
                                             validate_closed_manifold)


def test_closed_cube_is_valid():
    cube = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    v, f, rep = validate_closed_manifold(cube.vertices, cube.faces)
    assert rep["status"] == "NoError"
    assert rep["volume"] == pytest.approx(1.0, rel=1e-5)
    assert len(f) == 12 and v.dtype == np.float32


def test_open_box_is_rejected():
    cube = trimesh.creation.box()
    with pytest.raises(InvalidMesh):
        validate_closed_manifold(cube.vertices, cube.faces[:-2])  # one side missing
    assert manifold_report(cube.vertices, cube.faces[:-2])["status"] == "NotManifold"


def test_inside_out_cube_is_rejected():
    cube = trimesh.creation.box()
    with pytest.raises(InvalidMesh):
        validate_closed_manifold(cube.vertices, cube.faces[:, ::-1])
