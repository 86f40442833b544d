"""Two messages a user meets: an 8-bit depth image, and a file that is not a checkpoint."""
from __future__ import annotations

import argparse
import pickle

import cv2
import numpy as np
import pytest
import torch

from inference_data import frame_with_depth, model_config_dict, one_torch_thread, tiny_model_config  # noqa: F401
from mpf6d.checkpoint import CheckpointError, ObjectInfo, load_checkpoint, save_checkpoint
from mpf6d.cli.main import main
from mpf6d.errors import DataError
from mpf6d.inference import Estimator
from mpf6d.models import build_model


@pytest.fixture
def checkpoint(tmp_path):
    cfg = tiny_model_config()
    objects = [ObjectInfo(1, "mug", 0.1, False, np.zeros((20, 3), np.float32))]
    config = {"name": "tiny", "objects": [1], "model": model_config_dict(cfg), "train": {}}
    return save_checkpoint(tmp_path / "ck.pt", model_state=build_model(cfg, 1).state_dict(), config=config,
                           obj_ids=[1], objects=objects, epoch=1, step=1)


def _frame_files(folder, depth: np.ndarray) -> tuple[str, str]:
    rgb, _, _ = frame_with_depth()
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "a.png"), rgb[..., ::-1])
    cv2.imwrite(str(folder / "a_depth.png"), depth)
    return str(folder / "a.png"), str(folder / "a_depth.png")


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def test_an_8bit_depth_png_is_refused_by_predict(tmp_path, capsys, checkpoint):
    _, depth_m, _ = frame_with_depth()
    picture = np.round(depth_m / depth_m.max() * 255).astype(np.uint8)  # what a viewer saves
    rgb, depth = _frame_files(tmp_path / "in", picture)
    rc = main(["predict", "--checkpoint", str(checkpoint), "--rgb", rgb, "--depth", depth, "--K", "100,100,64,48",
               "--depth-scale", "0.001", "--out", str(tmp_path / "out")])
    err = _one_line_error(capsys)
    assert rc == 2 and "a_depth.png" in err and "8-bit" in err and "16-bit" in err and "metres" in err
    assert not (tmp_path / "out").exists()
    # the same picture in a folder of pairs, met when its frame is read
    folder = tmp_path / "frames"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    cv2.imwrite(str(folder / "rgb" / "a.png"), cv2.imread(rgb))
    cv2.imwrite(str(folder / "depth" / "a.png"), picture)
    rc = main(["predict", "--checkpoint", str(checkpoint), "--frames", str(folder), "--K", "100,100,64,48",
               "--depth-scale", "0.001", "--out", str(tmp_path / "out2")])
    assert rc == 2 and "8-bit" in _one_line_error(capsys)
    # a 16-bit PNG in millimetres is fine
    rgb, depth = _frame_files(tmp_path / "ok", np.round(depth_m * 1000).astype(np.uint16))
    assert main(["predict", "--checkpoint", str(checkpoint), "--rgb", rgb, "--depth", depth, "--K", "100,100,64,48",
                 "--depth-scale", "0.001", "--out", str(tmp_path / "out3"), "--no-overlay"]) == 0


def test_an_8bit_depth_array_is_refused_by_the_estimator(checkpoint):
    est = Estimator.from_checkpoint(checkpoint, device="cpu")
    rgb, depth_m, K = frame_with_depth()
    with pytest.raises(DataError, match=r"depth is 8-bit \(values 213\.\.255\): .*16-bit.*float in metres"):
        est.predict(rgb, np.round(depth_m / depth_m.max() * 255).astype(np.uint8), K, depth_scale=0.001)


def test_data_check_refuses_an_8bit_depth_in_a_dataset(tmp_path, capsys):
    from train_data import write_bop

    data = write_bop(tmp_path / "ds", num_frames=1)
    depth = data / "train" / "000000" / "depth" / "000000.png"
    cv2.imwrite(str(depth), (cv2.imread(str(depth), cv2.IMREAD_UNCHANGED) // 40).astype(np.uint8))
    assert main(["data", "check", str(data)]) == 2
    err = _one_line_error(capsys)
    assert "000000.png" in err and "8-bit" in err and "16-bit" in err


def _foreign_files(tmp_path) -> dict[str, tuple[str, str]]:
    """File name → (how it is made, what the message must say)."""
    (tmp_path / "notes.txt").write_text("remember to buy milk\n")
    torch.save({"conv.weight": torch.zeros(2, 2)}, tmp_path / "weights.pt")  # a bare state_dict
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    torch.save({"args": argparse.Namespace(lr=0.1)}, tmp_path / "objects.pt")  # torch.save of an object
    with open(tmp_path / "thing.pkl", "wb") as f:
        pickle.dump({"a": {1, 2}}, f)  # a plain pickle
    good = (tmp_path / "ck.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(good[: len(good) // 2])
    return {"notes.txt": "it is a text file", "weights.pt": "bare state_dict of 1 tensor",
            "tensor.pt": "a single tensor", "objects.pt": "pickled Python objects (e.g. argparse.Namespace)",
            "thing.pkl": "a plain Python pickle", "cut.pt": "truncated or corrupt"}


def test_a_file_that_is_not_a_checkpoint_says_so_and_never_suggests_an_unsafe_load(tmp_path, capsys, checkpoint):
    rgb, depth = _frame_files(tmp_path / "in", np.full((96, 128), 500, np.uint16))
    for name, says in _foreign_files(tmp_path).items():
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(tmp_path / name)
        msg = str(e.value)
        assert msg.startswith(f"{tmp_path / name}: not a") and "mpf6d checkpoint" in msg and says in msg, msg
        assert "weights_only" not in msg and "trust" not in msg, msg
        rc = main(["predict", "--checkpoint", str(tmp_path / name), "--rgb", rgb, "--depth", depth,
                   "--K", "100,100,64,48", "--depth-scale", "0.001", "--out", str(tmp_path / "out")])
        err = _one_line_error(capsys)
        assert rc == 2 and says in err and "weights_only" not in err
    assert load_checkpoint(checkpoint).objects[1].name == "mug"  # (a real one still loads)
