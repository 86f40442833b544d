"""`mpf6d synth --sequences`: test split of sequences (scene = sequence, frames in time order), checked from
the written files: smooth camera, objects that move only when they are movers, an object hidden and back
within 30 frames, an object leaving the view and back, determinism and resume, refusals, reading back."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mpf6d.cli.main import main
from mpf6d.errors import ConfigError
from mpf6d.render.config import Camera, DepthNoise, SequenceMotion, SynthConfig
from mpf6d.render.synth import synthesize

# LineMOD's intrinsics scaled to 80×60 (the same field of view, 1/64 of the pixels)
TINY = "71.55,71.7,40.16,29.76,80,60"
LENGTH = 80
MOTION = SequenceMotion()


def _cli(capsys, *args) -> tuple[int, str]:
    rc = main(["synth", "--no-progress", "--workers", "1", "--models", "default", *args])
    return rc, capsys.readouterr().err.strip()


@pytest.fixture(scope="module")
def seq_dataset(tmp_path_factory) -> Path:
    """Two table-layout sequences of 80 frames and two still train frames, through the CLI."""
    out = tmp_path_factory.mktemp("seq") / "table"
    rc = main(["synth", "--no-progress", "--workers", "1", "--models", "default", "--out", str(out), "--camera", TINY,
               "--train-frames", "2", "--sequences", "2", "--sequence-length", str(LENGTH), "--seed", "5"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def float_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("seq") / "float"
    cfg = SynthConfig(camera=Camera.parse(TINY), train_frames=0, test_frames=0, sequences=2, sequence_length=30,
                      seed=2, layout="float", elevation=(-90.0, 90.0))
    synthesize("default", out, cfg, workers=1, progress=False)
    return out


def _scene(out: Path, k: int) -> tuple[dict, dict, dict]:
    d = out / "test" / f"{k:06d}"
    return tuple(json.loads((d / name).read_text()) for name in ("scene_camera.json", "scene_gt.json",
                                                                   "scene_gt_info.json"))


def _w2c(cam: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam["cam_R_w2c"]).reshape(3, 3)
    T[:3, 3] = np.asarray(cam["cam_t_w2c"]) / 1000.0
    return T


def _m2c(g: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(g["cam_R_m2c"]).reshape(3, 3)
    T[:3, 3] = np.asarray(g["cam_t_m2c"]) / 1000.0
    return T


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _sequences(out: Path) -> list[int]:
    return sorted(int(p.name) for p in (out / "test").iterdir())


def test_layout_and_manifest(seq_dataset, tmp_path):
    out = seq_dataset
    assert _sequences(out) == [0, 1]
    for k in (0, 1):
        cams, gt, info = _scene(out, k)
        keys = [str(i) for i in range(LENGTH)]
        assert list(cams) == list(gt) == list(info) == keys  # frames 0..L-1 in order
        d = out / "test" / f"{k:06d}"
        assert sorted(p.stem for p in (d / "rgb").iterdir()) == [f"{i:06d}" for i in range(LENGTH)]
        assert len(list((d / "depth").iterdir())) == LENGTH
        n = len(gt["0"])
        assert all(len(v) == n for v in gt.values())  # the same objects in every frame, in the same order
        assert all([g["obj_id"] for g in v] == [g["obj_id"] for g in gt["0"]] for v in gt.values())
        assert len(list((d / "mask_visib").iterdir())) == len(list((d / "mask").iterdir())) == n * LENGTH
        assert all(len(c["cam_R_w2c"]) == 9 and len(c["cam_t_w2c"]) == 3 for c in cams.values())
    man = json.loads((out / "mpf6d_synth.json").read_text())
    assert man["sequences"] == {"split": "test", "count": 2, "length": LENGTH}
    assert man["frames"] == {"train": 2, "test": 2 * LENGTH}
    assert man["config"]["sequence_length"] == LENGTH and "motion" in man["config"]
    # the train split is still frames, the very frames a run without sequences renders
    still = tmp_path / "still"
    rc = main(["synth", "--no-progress", "--workers", "1", "--models", "default", "--out", str(still), "--camera", TINY,
               "--train-frames", "2", "--test-frames", "0", "--seed", "5"])
    assert rc == 0
    for p in sorted((still / "train").rglob("*")):
        if p.is_file():
            assert (out / p.relative_to(still)).read_bytes() == p.read_bytes(), p
    assert "sequences" not in json.loads((still / "mpf6d_synth.json").read_text())
    assert "sequence_length" not in SynthConfig().identity() and "motion" not in SynthConfig().identity()


@pytest.mark.parametrize("which", ["seq_dataset", "float_dataset"])
def test_camera_moves_smoothly(which, request):
    out = request.getfixturevalue(which)
    for k in _sequences(out):
        cams, _, _ = _scene(out, k)
        W2C = [_w2c(cams[str(i)]) for i in range(len(cams))]
        eyes = np.array([-T[:3, :3].T @ T[:3, 3] for T in W2C])
        steps = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
        turns = np.array([_angle_deg(b[:3, :3] @ a[:3, :3].T) for a, b in zip(W2C, W2C[1:])])
        assert steps.max() <= MOTION.camera_step_bound + 1e-6, steps.max()  # 2 cm a frame
        assert turns.max() <= MOTION.camera_turn_bound + 1e-4, turns.max()  # 3° a frame
        assert steps.min() > 1e-6 and np.median(steps) > 1e-3  # always moving, a few mm a frame
        assert turns.min() > 1e-4


@pytest.mark.parametrize("which", ["seq_dataset", "float_dataset"])
def test_objects_move_only_when_movers_and_slowly(which, request):
    from mpf6d.data import open_dataset

    out = request.getfixturevalue(which)
    models = open_dataset(out, "test").models
    table = which == "seq_dataset"
    movers = 0
    for k in _sequences(out):
        cams, gt, _ = _scene(out, k)
        frames = range(len(cams))
        world = [[np.linalg.inv(_w2c(cams[str(i)])) @ _m2c(g) for g in gt[str(i)]] for i in frames]
        moving = []
        for j in range(len(gt["0"])):
            poses = [world[i][j] for i in frames]
            drift = max(np.abs(T - poses[0]).max() for T in poses)
            if drift < 1e-7:  # a still object stays exactly where it is
                continue
            moving.append(j)
            steps = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(poses, poses[1:])]
            turns = [_angle_deg(b[:3, :3] @ a[:3, :3].T) for a, b in zip(poses, poses[1:])]
            assert max(steps) <= MOTION.object_step_max + 1e-7 and max(turns) <= MOTION.object_turn_max + 1e-4
            assert max(steps) > 1e-4 or max(turns) > 1e-2
            if table:  # slides and turns on the table: upright, at its height
                assert all(abs(T[2, 3] - poses[0][2, 3]) < 1e-7 and T[2, 2] > 1 - 1e-9 for T in poses)
        assert 1 <= len(moving) <= MOTION.moving_objects[1]
        movers += len(moving)
        # no interpenetration: a mover's footprint (table) or bounding sphere (float) meets no other object's
        ids = [g["obj_id"] for g in gt["0"]]
        pts = {o: models[o].points for o in ids}
        radius = {o: np.linalg.norm(p[:, :2] if table else p, axis=1).max() for o, p in pts.items()}
        for i in frames:
            for j in moving:
                for m in range(len(ids)):
                    if m == j:
                        continue
                    d = world[i][j][:3, 3] - world[i][m][:3, 3]
                    assert np.linalg.norm(d[:2] if table else d) >= radius[ids[j]] + radius[ids[m]] - 1e-4
    assert movers >= 2


def _visibility(out: Path, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(L, objects) visible fractions, and whether the object's centre projects into the image."""
    cams, gt, info = _scene(out, k)
    vis = np.array([[g["visib_fract"] for g in info[str(i)]] for i in range(len(info))])
    inside = np.zeros_like(vis, dtype=bool)
    for i in range(len(gt)):
        K = np.asarray(cams[str(i)]["cam_K"]).reshape(3, 3)
        for j, g in enumerate(gt[str(i)]):
            t = np.asarray(g["cam_t_m2c"])
            u, v = K[0, 0] * t[0] / t[2] + K[0, 2], K[1, 1] * t[1] / t[2] + K[1, 2]
            inside[i, j] = t[2] > 0 and 0 <= u < 80 and 0 <= v < 60
    return vis, inside


def _hidden_and_back(vis: np.ndarray, hidden: np.ndarray) -> bool:
    """An object visible (> 0.5), then ``hidden`` (with visib_fract < 0.1), then visible again."""
    for j in range(vis.shape[1]):
        seen = np.flatnonzero(vis[:, j] > 0.5)
        gone = np.flatnonzero(hidden[:, j] & (vis[:, j] < 0.1))
        if len(seen) and len(gone) and seen[0] < gone[0] and seen[-1] > gone[0]:
            return True
    return False


@pytest.mark.parametrize("which", ["seq_dataset", "float_dataset"])
def test_an_object_is_hidden_and_back_within_30_frames(which, request):
    """An occluder passes in front of a visible object within the first 30 frames (visib_fract < 0.1 with
    its centre in the image) and it is visible (> 0.5) again after."""
    out = request.getfixturevalue(which)
    for k in _sequences(out):
        vis, inside = _visibility(out, k)
        assert _hidden_and_back(vis[:30], inside[:30]), (k, np.round(vis[:30].T, 1))


def test_an_object_leaves_the_view_and_comes_back(seq_dataset):
    """A pan takes an object wholly out of the image (its centre outside, no pixel visible) and back."""
    for k in _sequences(seq_dataset):
        vis, inside = _visibility(seq_dataset, k)
        assert _hidden_and_back(vis, ~inside & (vis == 0)), (k, np.round(vis.T, 1))


def test_every_sequence_plans_its_events_early():
    """Without rendering: over many sequences of both layouts, the first occluder pass is over by frame 24
    and the first pan takes its object out of the image and brings it back, within the documented rates."""
    from mpf6d.render.backgrounds import BackgroundSource
    from mpf6d.render.frame import OCCLUDER_PANELS, distractor_pool
    from mpf6d.render.scene import Geometry
    from mpf6d.render.sequence import SequencePlan
    from mpf6d.render.synth import load_models

    geo = [Geometry.of(m.vertices) for m in load_models("default").meshes]
    for layout, elevation in (("table", (15.0, 80.0)), ("float", (-90.0, 90.0))):
        cfg = SynthConfig(camera=Camera.parse(TINY), test_frames=0, sequences=1, seed=9, layout=layout,
                          elevation=elevation)
        pool = [Geometry.of(m.vertices) for m in distractor_pool(cfg.seed)]
        bg = BackgroundSource(None, seed=cfg.seed, size=64, bank_size=4)
        for k in range(12):
            plan = SequencePlan(cfg, k, geo, pool, bg, OCCLUDER_PANELS)
            events = plan.events(100)
            occ = [e for e in events if e["kind"] == "occluder"]
            pans = [e for e in events if e["kind"] == "pan"]
            assert occ and occ[0]["frames"][1] <= 24, (layout, k, events)
            assert pans and abs(pans[0]["degrees"]) <= MOTION.pan_max, (layout, k, events)
            assert plan.frame(occ[0]["frames"][0] + 3).scene.occluders  # the panel is in the scene meanwhile


def test_frames_are_a_pure_function_of_seed_sequence_and_index(seq_dataset):
    """Frame 37 of sequence 1 rendered by a fresh renderer that never saw frames 0–36 (nor sequence 0)
    equals the written one, twice over."""
    from mpf6d.render.frame import FrameRenderer
    from mpf6d.render.sensor import depth_to_png_units
    from mpf6d.render.synth import load_models

    man = json.loads((seq_dataset / "mpf6d_synth.json").read_text())
    cfg = SynthConfig(camera=Camera.parse(TINY), train_frames=2, test_frames=0, sequences=2, sequence_length=LENGTH,
                      seed=5)
    assert json.loads(json.dumps(cfg.identity())) == man["config"]  # the settings the CLI rendered with
    ms = load_models("default")
    fr = FrameRenderer(ms.meshes, ms.obj_ids, cfg)
    try:
        a = fr.render_sequence(1, 37)
        b = fr.render_sequence(1, 37)
    finally:
        fr.release()
    d = seq_dataset / "test" / "000001"
    rgb = cv2.cvtColor(cv2.imread(str(d / "rgb" / "000037.png")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(d / "depth" / "000037.png"), cv2.IMREAD_UNCHANGED)
    for f in (a, b):
        assert (f.rgb == rgb).all()
        assert (depth_to_png_units(f.depth, cfg.depth_scale) == depth).all()
    assert [g.visib_fract for g in a.instances] == [g["visib_fract"] for g in _scene(seq_dataset, 1)[2]["37"]]


def test_resume_of_an_interrupted_run_gives_the_same_bytes(tmp_path, monkeypatch):
    """An interrupted run of one worker completes to the bytes of an uninterrupted run of two."""
    import mpf6d.render.synth as synth_mod

    cfg = SynthConfig(camera=Camera.parse(TINY), train_frames=0, test_frames=0, sequences=2, sequence_length=10,
                      seed=4, depth_noise=DepthNoise(edge_dropout=0.3))
    ref = tmp_path / "ref"
    synthesize("default", ref, cfg, workers=2, progress=False)  # (the resumed run has one worker)
    real = synth_mod._render_chunk
    calls = {"n": 0}

    def interrupted(tasks):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(tasks)

    monkeypatch.setattr(synth_mod, "_render_chunk", interrupted)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        synthesize("default", out, cfg, workers=1, progress=False)
    monkeypatch.setattr(synth_mod, "_render_chunk", real)
    s = synthesize("default", out, cfg, workers=1, progress=False)
    assert (s.rendered, s.skipped) == (8, 12)  # 3 chunks of 4 frames were finished
    files = sorted(p.relative_to(ref) for p in ref.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    for rel in files:
        assert (out / rel).read_bytes() == (ref / rel).read_bytes(), rel
    # more sequences extend the dataset: the first ones are left as they were
    more = synthesize("default", out, dataclasses.replace(cfg, sequences=3), workers=1, progress=False)
    assert (more.rendered, more.skipped) == (10, 20)
    assert json.loads((out / "mpf6d_synth.json").read_text())["sequences"]["count"] == 3


def test_refusals(tmp_path, capsys):
    out = tmp_path / "out"
    rc, err = _cli(capsys, "--out", str(out), "--camera", TINY, "--sequences", "2", "--test-frames", "5")
    assert rc == 2 and "--test-frames 5 with --sequences 2" in err and "leave out --test-frames" in err
    assert len(err.splitlines()) == 1 and not out.exists()
    with pytest.raises(ConfigError, match="test_frames=0"):
        SynthConfig(sequences=2).validate()  # Python: the default test_frames must be set to 0
    for bad in (["--sequences", "-1"], ["--sequences", "2", "--sequence-length", "0"]):
        rc, err = _cli(capsys, "--out", str(out), "--camera", TINY, *bad)
        assert rc == 2 and "--sequence" in err and not out.exists()
    # a sequence dataset, then reruns with other sequence settings or with still test frames: refused
    rc, _ = _cli(capsys, "--out", str(out), "--camera", TINY, "--train-frames", "0", "--sequences", "1",
                 "--sequence-length", "3")
    assert rc == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    rc, err = _cli(capsys, "--out", str(out), "--camera", TINY, "--train-frames", "0", "--sequences", "1",
                   "--sequence-length", "4")
    assert rc == 2 and "different dataset" in err and "sequence_length" in err
    rc, err = _cli(capsys, "--out", str(out), "--camera", TINY, "--train-frames", "0", "--test-frames", "3")
    assert rc == 2 and "different dataset" in err and "motion" in err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    rc, _ = _cli(capsys, "--out", str(out), "--camera", TINY, "--train-frames", "0", "--sequences", "1",
                 "--sequence-length", "3")
    assert rc == 0  # the same settings: complete, nothing to do


def test_reads_back_with_scenes_in_order(seq_dataset):
    from mpf6d.data import open_dataset, sequences

    ds = open_dataset(seq_dataset, "test")
    assert len(ds) == 2 * LENGTH
    seqs = sequences(ds)
    assert list(seqs) == [0, 1]
    for k, idx in seqs.items():
        assert [ds.frame_id(i) for i in idx] == [(k, f) for f in range(LENGTH)]
    assert sequences(seq_dataset, "test") == seqs
    assert sequences(open_dataset(seq_dataset, "train")) == {0: [0, 1]}
    _, gt, _ = _scene(seq_dataset, 1)
    frame = ds[seqs[1][5]]
    assert (frame.scene_id, frame.im_id) == (1, 5) and frame.rgb.shape == (60, 80, 3) and frame.depth.shape == (60, 80)
    assert [i.obj_id for i in frame.instances] == [g["obj_id"] for g in gt["5"]]
    assert np.allclose(frame.instances[0].t * 1000, gt["5"][0]["cam_t_m2c"])
    assert ds.is_synthetic(0)


def test_ground_truth_is_exact_in_sequence_frames(tmp_path):
    """The still frames' ground-truth checks hold for sequence frames (moving camera and objects, occluder
    panel, far background): the exact depth of every visible mask lies on the mesh under the GT pose, masks
    and counts agree, and surface points project into the full mask (objects inside the image)."""
    from scipy.spatial import cKDTree
    from test_synth import _read, _surface_samples

    out = tmp_path / "gt"
    cfg = SynthConfig(camera=Camera(150.0, 150.0, 79.5, 59.5, 160, 120), train_frames=0, test_frames=0, sequences=1,
                      sequence_length=14, seed=3, depth_noise=DepthNoise(enabled=False), rgb_noise=0.0,
                      distance=(0.45, 0.7))
    synthesize("default", out, cfg, workers=1, progress=False)
    cams, gt, info = _scene(out, 0)
    d = out / "test" / "000000"
    samples = {g["obj_id"]: _surface_samples(out / "models" / f"obj_{g['obj_id']:06d}.ply") for g in gt["0"]}
    trees = {o: cKDTree(v) for o, v in samples.items()}
    checked = 0
    for im in gt:
        K = np.asarray(cams[im]["cam_K"]).reshape(3, 3)
        depth = _read(d / "depth" / f"{int(im):06d}.png").astype(np.float64) * cams[im]["depth_scale"] / 1000.0
        union = np.zeros(depth.shape, bool)
        for k, (g, gi) in enumerate(zip(gt[im], info[im])):
            visib = _read(d / "mask_visib" / f"{int(im):06d}_{k:06d}.png") > 0
            full = _read(d / "mask" / f"{int(im):06d}_{k:06d}.png") > 0
            assert not (visib & ~full).any() and not (visib & union).any()
            union |= visib
            assert gi["px_count_visib"] == visib.sum() and gi["px_count_valid"] == int((depth[full] > 0).sum())
            assert gi["px_count_all"] >= full.sum()
            if visib.sum() < 30:
                continue
            R, t = np.asarray(g["cam_R_m2c"]).reshape(3, 3), np.asarray(g["cam_t_m2c"]) / 1000.0
            v, u = np.nonzero(visib)
            z = depth[v, u]
            assert (z > 0).all()
            pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
            dist, _ = trees[g["obj_id"]].query((pts - t) @ R)
            assert np.median(dist) < 1e-3, (im, k, np.median(dist))
            x0, y0, w, h = gi["bbox_obj"]
            if x0 > 0 and y0 > 0 and x0 + w < depth.shape[1] and y0 + h < depth.shape[0]:
                pc = samples[g["obj_id"]] @ R.T + t
                uv = np.rint(pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
                grown = cv2.dilate(full.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
                assert grown[uv[:, 1], uv[:, 0]].mean() > 0.999
            checked += 1
    assert checked >= 10
