"""Input checking, frame sources and overlays of the inference path (no network needed)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from mpf6d.errors import Mpf6dError
from mpf6d.inference.frames import as_input_frame, find_pairs, frames_from_folder, parse_K, prefetch, read_camera
from mpf6d.inference.inputs import InputWarning, prepare_depth, prepare_frame, prepare_K, prepare_rgb
from mpf6d.inference.visualize import BOX_EDGES, GREEN, box_corners, draw_poses

K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])


def test_rgb_layouts():
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    assert np.array_equal(prepare_rgb(rgb), rgb)
    assert np.array_equal(prepare_rgb(torch.from_numpy(rgb).permute(2, 0, 1)), rgb)  # torch CHW
    assert np.array_equal(prepare_rgb(rgb.astype(np.float32) / 255.0), rgb)  # float [0, 1]
    rgba = np.concatenate([rgb, np.full((48, 64, 1), 7, np.uint8)], axis=-1)
    assert np.array_equal(prepare_rgb(rgba), rgb)  # alpha dropped
    with pytest.warns(InputWarning, match="grayscale"):
        g = prepare_rgb(rgb[..., 0])
    assert g.shape == (48, 64, 3) and np.array_equal(g[..., 2], rgb[..., 0])
    with pytest.raises(Mpf6dError, match=r"float rgb must be in \[0, 1\]"):
        prepare_rgb(rgb.astype(np.float32))
    with pytest.raises(Mpf6dError, match="shape"):
        prepare_rgb(np.zeros((48, 64, 2), np.uint8))


def test_depth_units_and_errors():
    mm = np.full((48, 64), 800, np.uint16)
    mm[0, 0] = 0
    d = prepare_depth(mm, 0.001, (48, 64))
    assert d.dtype == np.float32 and d[1, 1] == pytest.approx(0.8) and d[0, 0] == 0
    with pytest.raises(Mpf6dError, match="depth_scale"):
        prepare_depth(mm, None, (48, 64))
    with pytest.raises(Mpf6dError, match="looks like millimetres"):
        prepare_depth(mm.astype(np.float32), None, (48, 64))
    with pytest.raises(Mpf6dError, match="depth is 32x48 but rgb is 64x48"):
        prepare_depth(np.ones((48, 32), np.float32), None, (48, 64))
    f = np.ones((48, 64), np.float32)
    f[0, :3] = [np.nan, np.inf, -1.0]
    assert np.all(prepare_depth(f, None, (48, 64))[0, :3] == 0)  # invalid → missing
    # the two unit slips with a scale: metres scaled again (0.8 mm), BOP's mm-per-unit taken as metres (800 m)
    with pytest.raises(Mpf6dError, match=r"median 0.0008 m, outside 0.05–30 m: a wrong depth unit"):
        prepare_depth(np.full((48, 64), 0.8, np.float32), 0.001, (48, 64))
    with pytest.raises(Mpf6dError, match=r"median 800 m, outside 0.05–30 m.*× 0.001"):
        prepare_depth(mm, 1.0, (48, 64))
    assert prepare_depth(np.full((48, 64), 8000, np.uint16), 1e-4, (48, 64))[1, 1] == pytest.approx(0.8)
    few = np.zeros((48, 64), np.uint16)
    few[0, 0] = 3  # one noisy pixel of 3,072 (3 mm): too few valid pixels to judge the unit
    assert prepare_depth(few, 0.001, (48, 64))[0, 0] == pytest.approx(0.003)


def test_K_checks_and_all_zero_depth_warns():
    assert np.allclose(prepare_K([500, 500, 32, 24]), K)
    bad = K.copy()
    bad[0, 2] = np.nan
    with pytest.raises(Mpf6dError, match="non-finite"):
        prepare_K(bad)
    with pytest.raises(Mpf6dError, match="positive focal"):
        prepare_K([0, 500, 32, 24])
    with pytest.raises(Mpf6dError, match=r"got \[32.0, 24.0, 1.0\] \(K looks transposed: pass K.T\)"):
        prepare_K(K.T)
    with pytest.raises(Mpf6dError, match=r"last row must be \[0, 0, 1\], got \[0.0, 1.0, 1.0\]$"):
        prepare_K(np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 1.0, 1]]))
    with pytest.warns(InputWarning, match="no valid pixel"):
        f = prepare_frame(np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.float32), K)
    assert not f.has_depth
    big = K.copy()
    big[:2, 2] = 2 * K[:2, 2] + 10  # a K of a frame twice this size
    with pytest.warns(InputWarning, match=r"principal point \(74, 58\) lies outside the 64x48 image"):
        prepare_frame(np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 0.5, np.float32), big)


def test_camera_json_and_K_string(tmp_path):
    (tmp_path / "camera.json").write_text(json.dumps({"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0,
                                                      "depth_scale": 0.1, "width": 640, "height": 480}))
    cam = read_camera(tmp_path / "camera.json")
    assert cam.K[0, 0] == 572.4 and cam.K[1, 2] == 242.0
    assert cam.depth_scale == pytest.approx(1e-4)  # BOP: 0.1 mm per unit = 1e-4 m per unit
    assert np.allclose(parse_K("500,500,32,24"), K)
    with pytest.raises(Mpf6dError, match="fx,fy,cx,cy"):
        parse_K("500,500")
    (tmp_path / "bad.json").write_text('{"fx": 1}')
    with pytest.raises(Mpf6dError, match="missing key"):
        read_camera(tmp_path / "bad.json")


def test_frame_folders(tmp_path):
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200  # red in RGB
    depth = np.full((48, 64), 750, np.uint16)
    for layout in ("sub", "flat"):
        d = tmp_path / layout
        if layout == "sub":
            (d / "rgb").mkdir(parents=True)
            (d / "depth").mkdir()
            cv2.imwrite(str(d / "rgb" / "000001.png"), rgb[..., ::-1])
            cv2.imwrite(str(d / "depth" / "000001.png"), depth)
        else:
            d.mkdir()
            cv2.imwrite(str(d / "a-color.png"), rgb[..., ::-1])
            cv2.imwrite(str(d / "a-depth.png"), depth)
        (frame,) = list(frames_from_folder(d))
        assert frame.rgb[0, 0, 0] == 200 and frame.rgb.dtype == np.uint8  # read back as RGB
        assert frame.depth.dtype == np.uint16 and frame.depth[0, 0] == 750
    # a camera's depth scale counts integer units: a float TIFF (metres) is read without it
    cam = read_camera(_camera_file(tmp_path, depth_scale=1.0))
    (tmp_path / "tiff" / "rgb").mkdir(parents=True)
    (tmp_path / "tiff" / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "tiff" / "rgb" / "000001.png"), rgb)
    cv2.imwrite(str(tmp_path / "tiff" / "depth" / "000001.tif"), np.full((48, 64), 0.75, np.float32))
    cv2.imwrite(str(tmp_path / "tiff" / "depth" / "000002.png"), depth)
    cv2.imwrite(str(tmp_path / "tiff" / "rgb" / "000002.png"), rgb)
    metres, units = list(frames_from_folder(tmp_path / "tiff", cam))
    assert metres.depth.dtype == np.float32 and metres.depth_scale is None
    assert units.depth_scale == pytest.approx(1e-3)
    for fr in (metres, units):
        assert prepare_depth(fr.depth, fr.depth_scale, (48, 64))[0, 0] == pytest.approx(0.75)
    from mpf6d.inference.predict import predict_to_folder, resolve_source

    class _Spy:  # the scale each frame reaches the estimator with
        scales: list = []

        def predict_prepared(self, rgb, depth, K, depth_scale=None):
            self.scales.append(depth_scale)
            raise Mpf6dError("spy")  # skipped (skip_bad): the next frame goes on

    spy = _Spy()
    with pytest.raises(Mpf6dError, match="no frames to predict on"):  # every frame "skipped" by the spy
        predict_to_folder(spy, frames_from_folder(tmp_path / "tiff", cam), tmp_path / "spy", camera=cam,
                          overlays=False, skip_bad=True)
    assert spy.scales[0] is None and spy.scales[1] == pytest.approx(1e-3)  # the TIFF stays metres
    from mpf6d.inference.frames import file_depth_scale

    # the API's torch depth: float metres stay metres, integer units take the camera's scale
    assert file_depth_scale(torch.full((4, 4), 0.75), cam) is None
    assert file_depth_scale(torch.full((4, 4), 750, dtype=torch.int32), cam) == pytest.approx(1e-3)
    for stem, scale in (("000001.tif", None), ("000002.png", 1e-3)):  # `mpf6d predict --rgb --depth --camera`
        source, _, _ = resolve_source(rgb=str(tmp_path / "tiff" / "rgb" / "000001.png"),
                                      depth=str(tmp_path / "tiff" / "depth" / stem), frames=None, data=None,
                                      split=None, camera=str(tmp_path / "camera.json"), K=None, depth_scale=None)
        assert next(source).depth_scale == (None if scale is None else pytest.approx(scale))
    # a camera file for another resolution is refused (its K does not apply)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 64.0, "cy": 48.0, "width": 128, "height": 96}))
    with pytest.raises(Mpf6dError, match=r"the camera's width is 128 px but this image's is 64 px \(64x48\)"):
        list(frames_from_folder(tmp_path / "tiff", read_camera(other)))
    with pytest.raises(Mpf6dError, match="the camera's width is 128 px"):
        resolve_source(rgb=str(tmp_path / "tiff" / "rgb" / "000001.png"),
                       depth=str(tmp_path / "tiff" / "depth" / "000002.png"), frames=None, data=None,
                       split=None, camera=str(other), K=None, depth_scale=None)
    other.write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 32.0, "cy": 48.0, "height": 96}))  # height only
    with pytest.raises(Mpf6dError, match="the camera's height is 96 px but this image's is 48 px"):
        list(frames_from_folder(tmp_path / "tiff", read_camera(other)))
    other.write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 32.0, "cy": 24.0, "width": "64"}))
    with pytest.raises(Mpf6dError, match="width must be a positive whole number of pixels, got '64'"):
        read_camera(other)
    other.write_text('{"fx": 500.0, "fy": 500.0, "cx": 32.0, "cy": 24.0, "width": Infinity}')
    with pytest.raises(Mpf6dError, match="width must be a positive whole number of pixels, got inf"):
        read_camera(other)
    # an explicit --depth-scale applies to a float image too (a float TIFF in millimetres)
    cv2.imwrite(str(tmp_path / "tiff" / "depth" / "000003.tif"), np.full((48, 64), 750.0, np.float32))
    source, _, _ = resolve_source(rgb=str(tmp_path / "tiff" / "rgb" / "000001.png"),
                                  depth=str(tmp_path / "tiff" / "depth" / "000003.tif"), frames=None, data=None,
                                  split=None, camera=str(tmp_path / "camera.json"), K=None, depth_scale=0.001)
    fr = next(source)
    assert fr.depth_scale == 0.001 and prepare_depth(fr.depth, fr.depth_scale, (48, 64))[0, 0] == pytest.approx(0.75)
    (tmp_path / "lonely").mkdir()
    cv2.imwrite(str(tmp_path / "lonely" / "x-color.png"), rgb)
    with pytest.raises(Mpf6dError, match="no depth image for colour image 'x'"):
        find_pairs(tmp_path / "lonely")
    assert as_input_frame((rgb, depth, K), 3).name == "frame_000003"
    with pytest.raises(Mpf6dError, match="expected"):
        as_input_frame(42)


class _Pose:
    def __init__(self, R, t):
        self.obj_id, self.name, self.R, self.t, self.confidence, self.mask = 1, "cube", R, t, 0.9, None


class _Model:
    points = np.array([[x, y, z] for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (-0.02, 0.02)] + [[0.0, 0.0, 0.0]])
    diameter = 0.069


def test_overlay_marks_projected_points():
    K640 = np.array([[572.4, 0, 320.0], [0, 573.6, 240.0], [0, 0, 1]])
    img = np.full((480, 640, 3), 40, np.uint8)
    R, t = np.eye(3), np.array([0.01, -0.02, 0.5])
    out = draw_poses(img, [_Pose(R, t)], K640, {1: _Model()}, show_box=False, show_axes=False, show_label=False)
    uvw = (_Model.points @ R.T + t) @ K640.T
    uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int)
    assert all(tuple(out[v, u]) == GREEN for u, v in uv)
    assert np.array_equal(img, np.full((480, 640, 3), 40, np.uint8))  # input untouched
    full = draw_poses(img, [_Pose(R, t)], K640, {1: _Model()})
    assert (full != 40).any(axis=-1).sum() > (out != 40).any(axis=-1).sum()  # box, axes, label added
    assert len(BOX_EDGES) == 12 and box_corners(_Model.points).shape == (8, 3)


def _camera_file(folder, depth_scale: float):
    path = folder / "camera.json"
    path.write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 32.0, "cy": 24.0, "depth_scale": depth_scale}))
    return path


def test_a_datasets_unreadable_frame_is_skipped_on_request(tmp_path):
    """`mpf6d predict --data D --skip-bad-frames`: a frame whose image does not decode comes as a BadFrame named
    by its scene and image ids; without the flag it stops the source with the reader's error."""
    from mpf6d.data import open_dataset
    from mpf6d.inference.frames import BadFrame, frames_from_dataset
    from train_data import write_bop

    root = write_bop(tmp_path / "ds", num_frames=3, split="test")
    (root / "test" / "000000" / "rgb" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    ds = open_dataset(root, "test")
    frames = list(frames_from_dataset(ds, skip_bad=True))
    assert [type(f).__name__ for f in frames] == ["InputFrame", "BadFrame", "InputFrame"]
    assert isinstance(frames[1], BadFrame) and frames[1].name == "000000_000001"
    with pytest.raises(Mpf6dError, match="RGB image"):
        list(frames_from_dataset(ds))
    from mpf6d.inference.frames import iter_frames

    with pytest.raises(Mpf6dError, match="RGB image"):  # Estimator.stream on such a source: the frame's own error
        list(iter_frames(frames_from_dataset(ds, skip_bad=True)))


def test_prefetch_keeps_the_order_raises_where_the_source_failed_and_stops_its_thread():
    import threading
    import time

    assert list(prefetch(iter(range(50)), ahead=3)) == list(range(50))
    assert list(prefetch(range(5), ahead=0)) == list(range(5))  # no thread

    def failing():
        yield from range(3)
        raise Mpf6dError("frame 3: cannot read depth")

    got = []
    with pytest.raises(Mpf6dError, match="frame 3"):
        for x in prefetch(failing(), ahead=2):
            got.append(x)
    assert got == [0, 1, 2]  # every frame before the bad one, then its error

    read = []

    def counted():
        for i in range(10 ** 6):
            read.append(i)
            yield i

    it = prefetch(counted(), ahead=2)
    assert next(it) == 0
    deadline = time.monotonic() + 5.0
    while len(read) < 4 and time.monotonic() < deadline:  # the thread reads on while the consumer works
        time.sleep(0.01)
    assert any(t.name == "mpf6d-prefetch" for t in threading.enumerate())
    assert 4 <= len(read) <= 4 + 1  # the first, two queued, one in hand: bounded
    it.close()  # a consumer that stops early (max_frames) ends the reading thread
    assert not any(t.name == "mpf6d-prefetch" for t in threading.enumerate())
