"""Objects carry their names: a user's ``cat.ply`` is ``cat`` in the dataset, the checkpoint, the
Estimator's results and ``poses.json``; the default objects and LineMOD's models keep theirs."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import trimesh

from mpf6d.checkpoint import load_checkpoint
from mpf6d.config import load_config
from mpf6d.data import BopDataset
from mpf6d.data.names import LINEMOD_DIAMETERS_MM, names_from_models_info
from mpf6d.render.config import Camera, DepthNoise, SynthConfig
from mpf6d.render.synth import load_models, synthesize
from mpf6d.training.distributed import DistContext
from mpf6d.training.trainer import BEST, Trainer, plan_run
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")
LINEMOD_MODELS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "linemod_models"


def _write_cat(folder: Path) -> Path:
    """An asymmetric two-box part in millimetres, as a user's CAD export ``cat.ply``."""
    folder.mkdir()
    a = trimesh.creation.box(extents=(80.0, 40.0, 30.0))
    b = trimesh.creation.box(extents=(20.0, 40.0, 50.0))
    b.apply_translation((30.0, 0.0, 40.0))
    trimesh.util.concatenate([a, b]).export(folder / "cat.ply")
    return folder


def _cfg() -> SynthConfig:
    """Two small frames of one object, no clutter: a second's rendering."""
    return SynthConfig(camera=Camera(200.0, 200.0, 79.5, 59.5, 160, 120), train_frames=2, test_frames=0, seed=3,
                       distance=(0.3, 0.35), objects_per_frame=(1, 1), distractors=(0, 0), occluder_prob=0.0,
                       depth_noise=DepthNoise(enabled=False))


@pytest.fixture(scope="module")
def cat_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("names")
    synthesize(_write_cat(root / "meshes"), root / "data", _cfg(), units="mm", workers=1, progress=False)
    return root / "data"


def test_a_users_mesh_keeps_its_file_name_in_the_dataset(cat_data):
    info = json.loads((cat_data / "models" / "models_info.json").read_text())
    assert info["1"]["name"] == "cat"
    assert BopDataset(cat_data).models[1].name == "cat"
    # a dataset rendered before models_info.json carried names: the synth manifest still names it
    del info["1"]["name"]
    (cat_data / "models" / "models_info.json").write_text(json.dumps(info))
    assert BopDataset(cat_data).models[1].name == "cat"


def test_rerunning_synth_on_a_dataset_without_names_accepts_it_and_adds_them(cat_data):
    info_path = cat_data / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    info["1"].pop("name", None)
    info_path.write_text(json.dumps(info, indent=2))
    s = synthesize(cat_data.parent / "meshes", cat_data, _cfg(), units="mm", workers=1, progress=False)
    assert (s.rendered, s.skipped) == (0, 2)  # the same dataset: nothing rendered again
    assert json.loads(info_path.read_text())["1"]["name"] == "cat"


def test_the_name_reaches_the_checkpoint_estimator_results_and_poses_json(cat_data, tmp_path):
    from mpf6d.inference import Estimator
    from mpf6d.inference.bench import object_label_map, synthetic_frame
    from mpf6d.inference.inputs import prepare_frame
    from mpf6d.inference.predict import InputFrame, poses_to_json

    plan = plan_run(load_config("small", FAST), cat_data, tmp_path / "run")
    trainer = Trainer(plan, DistContext())
    try:
        path = trainer._save(BEST, with_state=False)  # the checkpoint exactly as training writes it
    finally:
        trainer.logger.close()
    assert load_checkpoint(path).objects[1].name == "cat"
    est = Estimator.from_checkpoint(path, device="cpu")
    rgb, depth, K = synthetic_frame((120, 160))
    label = object_label_map(1, 1, (120, 160), est.model_config.seg_input_downsample)
    poses = est._run([prepare_frame(rgb, depth, K)], label_override=label)[0]  # a mask for class 1
    assert [p.name for p in poses] == ["cat"]
    doc = poses_to_json(InputFrame(rgb=rgb, depth=depth, K=K, name="f"), K, poses, 0.1, (120, 160))
    assert doc["poses"][0]["name"] == "cat" and doc["poses"][0]["obj_id"] == 1


def test_default_objects_and_linemod_ids_keep_their_names():
    default = load_models("default")
    assert default.info[1]["name"] == "drill" and dict(zip(default.obj_ids, default.names))[3] == "mug"
    # BOP's lm models_info carries no names: LineMOD's obj_ids and diameters identify its models
    lm = {o: {"diameter": d} for o, d in LINEMOD_DIAMETERS_MM.items()}
    assert names_from_models_info(lm)[4] == "cam" and names_from_models_info(lm)[15] == "phone"
    lmo = {o: lm[o] for o in (1, 5, 6, 8, 9, 10, 11, 12)}
    assert [names_from_models_info(lmo)[o] for o in (1, 9, 12)] == ["ape", "duck", "holepuncher"]
    # another dataset's obj 1..3 (other sizes), or one model off: the BOP stems
    other = {1: {"diameter": 102.1}, 2: {"diameter": 90.0}}
    assert names_from_models_info(other) == {1: "obj_000001", 2: "obj_000002"}
    # a name in models_info wins
    assert names_from_models_info({1: {"diameter": 102.099, "name": "monkey"}}) == {1: "monkey"}


@pytest.mark.skipif(not LINEMOD_MODELS.is_dir(), reason="shared LineMOD meshes not available")
def test_linemod_meshes_in_bop_files_get_linemod_names():
    m = load_models(LINEMOD_MODELS)
    assert dict(zip(m.obj_ids, m.names)) == {1: "ape", 5: "can", 8: "driller", 10: "eggbox", 11: "glue",
                                             12: "holepuncher"}
    assert m.info[8]["name"] == "driller"
