"""The model points a checkpoint carries: spread evenly over the mesh's surface, in metres, and the export
that re-draws them for a checkpoint written before (``mpf6d export --weights-only --objects-from``)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mpf6d.checkpoint import OBJECT_POINTS, ObjectInfo, load_checkpoint, save_checkpoint, save_weights_only
from mpf6d.data.surface import surface_points
from mpf6d.data.types import ObjectModel
from mpf6d.errors import ConfigError

HALF_MM = np.array([50.0, 30.0, 20.0])  # a 100 × 60 × 40 mm box


def crowded_box(path, grid: int = 40) -> ObjectModel:
    """A box PLY in mm whose +z face is a ``grid`` × ``grid`` mesh of small triangles (the other five faces
    two triangles each): nearly all vertices on one face, as a scan crowds them where it had detail."""
    box = trimesh.creation.box(extents=2 * HALF_MM)
    keep = ~np.isclose(box.triangles_center[:, 2], HALF_MM[2])
    g = np.linspace(-1, 1, grid + 1)
    x, y = np.meshgrid(g * HALF_MM[0], g * HALF_MM[1], indexing="ij")
    top_v = np.stack([x.ravel(), y.ravel(), np.full(x.size, HALF_MM[2])], 1)
    idx = np.arange(x.size).reshape(grid + 1, grid + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    top_f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]) + len(box.vertices)
    mesh = trimesh.Trimesh(np.concatenate([box.vertices, top_v]), np.concatenate([box.faces[keep], top_f]),
                           process=False)
    mesh.export(path)
    verts_m = np.asarray(mesh.vertices) / 1000
    return ObjectModel(3, "box", verts_m, float(np.linalg.norm(2 * HALF_MM)) / 1000, mesh_path=str(path))


def top_share(points_m: np.ndarray) -> float:
    return float(np.isclose(points_m[:, 2], HALF_MM[2] / 1000, atol=1e-6).mean())


AREA_TOP = (2 * HALF_MM[0]) * (2 * HALF_MM[1]) / (2 * (4 * HALF_MM[0] * HALF_MM[1] + 4 * HALF_MM[0] * HALF_MM[2]
                                                     + 4 * HALF_MM[1] * HALF_MM[2]))  # 6000 / 20800 mm²


def test_surface_points_are_on_the_surface_in_metres_and_spread_by_area(tmp_path):
    model = crowded_box(tmp_path / "box.ply")
    assert top_share(model.points) > 0.95  # the vertices: nearly all on the top face
    pts = surface_points(model, 800, seed=0)
    assert pts is not None and 0.6 * 800 <= len(pts) <= 800  # rejection sampling: somewhat fewer
    half_m = HALF_MM / 1000
    assert np.all(np.abs(pts) <= half_m + 1e-6)  # metres, inside the box ...
    assert np.all(np.isclose(np.abs(pts), half_m, atol=1e-6).any(1))  # ... and each on one of its faces
    assert top_share(pts) == pytest.approx(AREA_TOP, abs=0.05)  # 0.29: by area, not by vertex
    assert np.array_equal(pts, surface_points(model, 800, seed=0))  # the same seed, the same points


def test_no_mesh_a_point_cloud_or_another_objects_points_give_none(tmp_path):
    model = crowded_box(tmp_path / "box.ply")
    assert surface_points(ObjectModel(3, "box", model.points, model.diameter), 100) is None  # no mesh_path
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(model.points * 1000).export(cloud)
    assert surface_points(ObjectModel(3, "box", model.points, model.diameter, mesh_path=str(cloud)), 100) is None
    other = ObjectModel(3, "box", model.points * 1.5, model.diameter * 1.5, mesh_path=model.mesh_path)
    assert surface_points(other, 100) is None  # the mesh's extent matches no unit of these points


def test_object_info_carries_surface_points_or_else_vertices(tmp_path):
    model = crowded_box(tmp_path / "box.ply")
    info = ObjectInfo.from_model(model)
    assert 0.6 * OBJECT_POINTS < len(info.points) <= OBJECT_POINTS
    assert top_share(info.points) == pytest.approx(AREA_TOP, abs=0.05)
    bare = ObjectInfo.from_model(ObjectModel(3, "box", model.points, model.diameter), num_points=300)
    assert len(bare.points) == 300 and top_share(bare.points) > 0.9  # drawn from the vertices, as before


def _checkpoint(path, model: ObjectModel):
    old = ObjectInfo.from_model(ObjectModel(3, "box", model.points, model.diameter), num_points=500)
    save_checkpoint(path, model_state={"w": torch.zeros(2)}, config={"name": "t", "model": {}, "train": {}},
                    obj_ids=[3], objects=[old], epoch=1, step=10)
    return path


def test_weights_only_copy_redraws_the_points_of_the_same_objects(tmp_path):
    model = crowded_box(tmp_path / "box.ply")
    src = _checkpoint(tmp_path / "old.pt", model)
    save_weights_only(src, tmp_path / "new.pt", models={3: model})
    before, after = load_checkpoint(src).objects[3], load_checkpoint(tmp_path / "new.pt").objects[3]
    assert len(before.points) == 500 and top_share(before.points) > 0.9
    assert len(after.points) > 0.6 * OBJECT_POINTS and top_share(after.points) == pytest.approx(AREA_TOP, abs=0.05)
    assert (after.name, after.diameter, after.symmetric) == (before.name, before.diameter, before.symmetric)
    assert torch.equal(load_checkpoint(tmp_path / "new.pt").model_state["w"], torch.zeros(2))
    with pytest.raises(ConfigError, match="no obj_id 3"):
        save_weights_only(src, tmp_path / "x.pt", models={4: model})
    bigger = crowded_box(tmp_path / "big.ply")
    bigger.diameter *= 1.2
    with pytest.raises(ConfigError, match="not the one"):
        save_weights_only(src, tmp_path / "x.pt", models={3: bigger})


def test_export_cli_objects_from_redraws_and_needs_weights_only(tmp_path, capsys, monkeypatch):
    import mpf6d.data
    from mpf6d.cli.main import main

    model = crowded_box(tmp_path / "box.ply")
    src = _checkpoint(tmp_path / "old.pt", model)
    opened = []

    class Dataset:  # what open_dataset gives: the models by obj_id
        def __init__(self, path):
            opened.append(path)
            self.models = {3: model}

    monkeypatch.setattr(mpf6d.data, "open_dataset", Dataset)
    assert main(["export", "--checkpoint", str(src), "--out", str(tmp_path / "new.pt"), "--weights-only",
                 "--objects-from", "DATA"]) == 0
    assert opened == ["DATA"] and "re-drawn from DATA's meshes" in capsys.readouterr().out
    assert top_share(load_checkpoint(tmp_path / "new.pt").objects[3].points) == pytest.approx(AREA_TOP, abs=0.05)
    assert main(["export", "--checkpoint", str(src), "--out", str(tmp_path / "b.onnx"),
                 "--objects-from", "DATA"]) != 0
    assert "--objects-from only goes with --weights-only" in capsys.readouterr().err


def test_weights_only_copy_refuses_a_mesh_it_cannot_sample(tmp_path):
    model = crowded_box(tmp_path / "box.ply")
    src = _checkpoint(tmp_path / "old.pt", model)
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(model.points * 1000).export(cloud)
    no_faces = ObjectModel(3, "box", model.points, model.diameter, mesh_path=str(cloud))
    with pytest.raises(ConfigError, match="no surface points"):  # not the vertices again, silently
        save_weights_only(src, tmp_path / "x.pt", models={3: no_faces})
