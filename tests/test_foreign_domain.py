"""bench/foreign_domain.py: frames of the LineMOD meshes from another renderer (Mitsuba 3) in BOP layout.

Two frames are rendered here at 2 samples a pixel; their ground truth must agree with the meshes projected
through the written intrinsics (the OpenCV convention our readers use), and ``open_dataset`` must read them
as it reads any BOP set.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

pytest.importorskip("mitsuba")

from mpf6d.data import open_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / ".." / "shared" / "data" / "linemod_models"
sys.path.insert(0, str(REPO / "bench"))
import foreign_domain  # noqa: E402


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    if not MODELS.is_dir():
        pytest.skip("../shared/data/linemod_models is not here")
    out = tmp_path_factory.mktemp("foreign")
    assert foreign_domain.main(["--out", str(out), "--split", "test", "--seed", "3", "--frames", "2",
                                "--spp", "2"]) == 0
    return out


def _silhouette(mesh: trimesh.Trimesh, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The mesh's silhouette, its triangles filled at their projected pixels (metres, OpenCV pixels)."""
    V = np.asarray(mesh.vertices) * 0.001 @ R.T + t
    uv = V[:, :2] / V[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    sil = np.zeros((foreign_domain.HEIGHT, foreign_domain.WIDTH), np.uint8)
    for tri in np.asarray(mesh.faces):
        cv2.fillConvexPoly(sil, np.round(uv[tri] * 16).astype(np.int32), 1, shift=4)
    return sil > 0


def _depth_offset(depth: np.ndarray, visible: np.ndarray, points: np.ndarray, R: np.ndarray, t: np.ndarray,
                  K: np.ndarray) -> float | None:
    """Median of observed depth − the nearest surface point's z (``points`` ``(N, 3)`` metres, dense on the
    mesh's surface) over the visible mask's pixels that they project to (metres; None with under 200). Pixels whose depth is more than 5 cm
    off (the wall behind an edge) are left out; the depth noise (1–2 mm) averages out."""
    P = points @ R.T + t
    uv = np.round(P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(int)
    H, W = depth.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    front = np.full((H, W), np.inf)
    np.minimum.at(front, (uv[inside, 1], uv[inside, 0]), P[inside, 2])
    near = visible & np.isfinite(front) & (depth > 0) & (np.abs(depth - front) < 0.05)
    return float(np.median(depth[near] - front[near])) if near.sum() >= 200 else None


def test_foreign_frames_are_a_bop_set_whose_masks_fit_the_poses(foreign):
    ds = open_dataset(foreign, "test")
    assert len(ds) == 2
    meta = json.loads((foreign / "foreign_domain.json").read_text())
    assert meta["renderer"].startswith("mitsuba") and not any("skimage" in p for p in meta["photos"])
    assert len(meta["photos"]) >= 2  # matplotlib's and scikit-learn's
    checked = 0
    for j in range(len(ds)):
        f = ds[j]
        assert f.rgb.shape == (480, 640, 3) and f.rgb.std() > 10  # a picture, not a blank
        assert 1 <= len(f.instances) <= 4
        for g in f.instances:
            full = cv2.imread(str(foreign / "test" / "000000" / "mask" / f"{j:06d}_{g.gt_index:06d}.png"), 0) > 0
            assert g.mask.sum() <= full.sum() and not (g.mask & ~full).any()  # visible ⊂ full
            assert g.visib_fract == pytest.approx(g.mask.sum() / full.sum())
            mesh = trimesh.load(foreign / "models" / f"obj_{g.obj_id:06d}.ply", process=False)
            sil = _silhouette(mesh, g.R, g.t, f.K)
            assert (full & sil).sum() / (full | sil).sum() > 0.9  # the pose and K give the rendered mask
            ys, xs = np.nonzero(full)
            ys2, xs2 = np.nonzero(sil)
            assert abs(xs.mean() - xs2.mean()) < 0.6 and abs(ys.mean() - ys2.mean()) < 0.6  # no half-pixel shift
            surface = trimesh.sample.sample_surface(mesh, 200_000, seed=0)[0] * 0.001  # mm → m
            offset = _depth_offset(f.depth, g.mask, surface, g.R, g.t, f.K)
            if offset is not None:  # the depth is the surface the pose puts there, not one shifted along z
                assert abs(offset) < 0.002, offset
            checked += 1
    assert checked >= 2


def test_the_depth_noise_is_not_ours_and_has_the_stated_size():
    rng = np.random.default_rng(0)
    z = np.full((480, 640), 1.0)
    noisy = foreign_domain.kinect_noise(z, rng)
    kept = noisy > 0
    assert 0.99 < kept.mean() < 0.999  # 0.5 % dropouts, no edges on a flat wall
    sigma = 0.0012 + 0.0019 * 0.6 ** 2
    assert np.std(noisy[kept] - 1.0) == pytest.approx(np.sqrt(sigma ** 2 + 0.001 ** 2 / 12), rel=0.1)
    assert np.allclose(noisy[kept] * 1000, np.round(noisy[kept] * 1000))  # 1 mm steps
