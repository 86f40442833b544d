"""recipes/<model>.sh, the chains that rebuild the shipped checkpoints: the first stage (the data) at toy
size, its skip on a rerun, the stage logic on a dry run (RECIPE_DRY_RUN=1 prints every command), and the
last training stage's settings against the config stored in the shipped checkpoint, so that a recipe
cannot drift from what was shipped. No training runs here (hours); the data stage takes seconds."""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
LINEMOD_MODELS = ROOT / ".." / "shared" / "data" / "linemod_models"

# per recipe: its stages in order and the data sets its first stage renders
RECIPE_INFO = {
    "demo_small": {
        "stages": ["data", "joint_gt", "joint_pred", "anneal", "seg_stride4", "seg_instance", "export", "eval"],
        "sets": ["ship_data", "ship_data2", "ship_val", "demo_test"],
    },
    "linemod_synth_small": {
        "stages": ["data", "warm_start", "joint", "anneal", "anneal2", "seg_stride4", "seg_instance",
                   "seg_fullres", "seg_fullres2", "seg_fullres3", "seg_transfer", "export", "eval"],
        "sets": ["lm_ship_data", "lm_ship_test", "lm_ship_test_hard"],
    },
}
RECIPE_NAMES = sorted(RECIPE_INFO)


def _mpf6d() -> str:
    here = Path(sys.executable).with_name("mpf6d")
    found = str(here) if here.is_file() else shutil.which("mpf6d")
    if found is None:
        pytest.skip("no mpf6d command (pip install -e .)")
    return found


def _recipe(name: str, run_dir: Path, **env: str) -> subprocess.CompletedProcess:
    """Run recipes/NAME.sh RUN_DIR with the given RECIPE_* variables (and no others from the caller)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("RECIPE_") and k != "DEMO_RUN_DIR"}
    base.update(MPF6D=_mpf6d(), **env)
    return subprocess.run(["bash", str(RECIPES / f"{name}.sh"), str(run_dir)], env=base, capture_output=True,
                          text=True, timeout=300)


def _commands(stdout: str) -> list[list[str]]:
    """The commands a dry run printed ("+ ARG ..."), split as the shell would."""
    return [shlex.split(line[2:]) for line in stdout.splitlines() if line.startswith("+ ") and "+ #" not in line]


def _mpf6d_commands(stdout: str, sub: str) -> list[list[str]]:
    return [c[2:] for c in _commands(stdout) if len(c) > 1 and Path(c[0]).name == "mpf6d" and c[1] == sub]


def _option(argv: list[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv else None


def _sets(argv: list[str]) -> list[str]:
    """The values after --set, up to the next option."""
    if "--set" not in argv:
        return []
    out = []
    for a in argv[argv.index("--set") + 1:]:
        if a.startswith("--"):
            break
        out.append(a)
    return out


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every path under root (links not followed) with its mtime and size."""
    snap = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            st = p.lstat()
            snap[str(p.relative_to(root))] = (st.st_mtime_ns, st.st_size)
    return snap


def _skip_without_meshes(name: str) -> None:
    if name == "linemod_synth_small" and not LINEMOD_MODELS.is_dir():
        pytest.skip("shared LineMOD meshes not available")


@pytest.mark.parametrize("name", RECIPE_NAMES + ["lib"])  # lib.sh: the machinery the recipes source
def test_script_is_valid_bash(name):
    r = subprocess.run(["bash", "-n", str(RECIPES / f"{name}.sh")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("name", RECIPE_NAMES)
def test_data_stage_at_toy_size_then_skipped(name, tmp_path):
    _skip_without_meshes(name)
    run_dir = tmp_path / "run"
    plan = _recipe(name, run_dir, RECIPE_TOY="1", RECIPE_STAGES="data", RECIPE_DRY_RUN="1")
    assert plan.returncode == 0, plan.stderr
    planned = {Path(_option(c, "--out")).name: (int(_option(c, "--train-frames")), int(_option(c, "--test-frames")))
               for c in _mpf6d_commands(plan.stdout, "synth")}
    assert sorted(planned) == sorted(RECIPE_INFO[name]["sets"])
    assert all(n in (0, 2) for counts in planned.values() for n in counts), planned  # toy: 2 frames a split
    assert not run_dir.exists()  # a dry run writes nothing

    r = _recipe(name, run_dir, RECIPE_TOY="1", RECIPE_STAGES="data")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "== stage data: start" in r.stdout and "== stage data: done" in r.stdout
    assert (run_dir / ".done" / "data").is_file()
    assert not (run_dir / "train").exists()  # only the stage asked for ran
    for set_name, (train, test) in planned.items():
        ds = run_dir / "data" / set_name
        manifest = json.loads((ds / "mpf6d_synth.json").read_text())
        assert manifest["frames"] == {"train": train, "test": test}, set_name
        for split, n in (("train", train), ("test", test)):
            assert len(list(ds.glob(f"{split}/*/rgb/*.png"))) == n, (set_name, split)
            assert len(list(ds.glob(f"{split}/*/depth/*.png"))) == n, (set_name, split)
            for scene in ds.glob(f"{split}/*"):
                assert len(json.loads((scene / "scene_gt.json").read_text())) == len(list(scene.glob("rgb/*.png")))
        assert len(list((ds / "models").glob("obj_*.ply"))) == 6
    if name == "demo_small":  # seeds 100 and 101 joined: their scene folders linked in order
        from mpf6d.data import open_dataset

        union = run_dir / "data" / "ship_union"
        links = sorted((union / "train").iterdir())
        assert [p.name for p in links] == ["000000", "000001"] and all(p.is_symlink() for p in links)
        assert [os.readlink(p) for p in links] == ["../../ship_data/train/000000", "../../ship_data2/train/000000"]
        assert len(open_dataset(union, split="train")) == 4

    before = _snapshot(run_dir)
    again = _recipe(name, run_dir, RECIPE_TOY="1", RECIPE_STAGES="data")
    assert again.returncode == 0, again.stdout + again.stderr
    assert "== stage data: skip" in again.stdout and "== stage data: start" not in again.stdout
    assert "mpf6d synth" not in again.stdout + again.stderr
    assert _snapshot(run_dir) == before  # nothing written, the marker included

    other_size = _recipe(name, run_dir, RECIPE_STAGES="data")  # full size into a toy RUN_DIR: refused
    assert other_size.returncode == 2 and "choose another RUN_DIR" in other_size.stderr
    assert _snapshot(run_dir) == before


@pytest.mark.parametrize("name", RECIPE_NAMES)
def test_dry_run_commands_parse_and_configs_load(name, tmp_path):
    from mpf6d.checkpoint import INFERENCE_KEYS
    from mpf6d.cli.main import build_parser
    from mpf6d.config import load_config

    run_dir = tmp_path / "run"
    r = _recipe(name, run_dir, RECIPE_DRY_RUN="1")
    assert r.returncode == 0, r.stderr
    own = [line.split()[2].rstrip(":") for line in r.stdout.splitlines() if line.startswith("== stage ")]
    # the linemod recipe runs demo_small's first two stages inside its warm_start
    nested = RECIPE_INFO["demo_small"]["stages"][:2] if name == "linemod_synth_small" else []
    expected = list(RECIPE_INFO[name]["stages"])
    if nested:
        i = expected.index("warm_start") + 1
        expected[i:i] = nested
    assert own == expected
    assert "The card's figures" in r.stdout
    assert not run_dir.exists()
    parser = build_parser()
    commands = [c for c in _commands(r.stdout) if Path(c[0]).name == "mpf6d"]
    assert {c[1] for c in commands} == {"synth", "train", "export", "eval"}
    for c in commands:
        parser.parse_args(c[1:])  # SystemExit on a flag the CLI does not take
    trains = _mpf6d_commands(r.stdout, "train")
    for argv in trains:
        if "--resume" in argv:
            continue
        load_config(_option(argv, "--config"), _sets(argv))  # ConfigError on an unknown key or a bad value
    for argv in _mpf6d_commands(r.stdout, "export"):
        assert "--weights-only" in argv
        assert {s.split("=", 1)[0].removeprefix("model.") for s in _sets(argv)} <= set(INFERENCE_KEYS)

    bad = _recipe(name, run_dir, RECIPE_DRY_RUN="1", RECIPE_STAGES="data nonsense")
    assert bad.returncode == 2 and "unknown stage 'nonsense'" in bad.stderr


def test_interrupted_training_stage_resumes(tmp_path):
    """A stage whose run folder has a last.pt resumes it; one stopped before its first checkpoint starts over."""
    run_dir = tmp_path / "run"
    (run_dir / "train" / "anneal").mkdir(parents=True)
    (run_dir / "train" / "anneal" / "last.pt").write_bytes(b"")
    (run_dir / "train" / "seg_stride4").mkdir(parents=True)
    (run_dir / "train" / "seg_stride4" / "config.yaml").write_text("name: small\n")
    r = _recipe("demo_small", run_dir, RECIPE_DRY_RUN="1", RECIPE_STAGES="anneal seg_stride4")
    assert r.returncode == 0, r.stderr
    anneal, seg = _mpf6d_commands(r.stdout, "train")
    assert "--resume" in anneal and "--config" not in anneal and "--init" not in anneal
    assert _option(anneal, "--out") == str(run_dir / "train" / "anneal")
    assert "stopped before its first checkpoint" in r.stdout
    assert ["rm", "-rf", "--", str(run_dir / "train" / "seg_stride4")] in _commands(r.stdout)
    assert "--resume" not in seg and _option(seg, "--config").endswith("recipes/demo_small/seg_stride4.yaml")


def _frames(stdout: str, set_name: str) -> int:
    """Training frames of a data set in a dry run's plan: its synth command's, or a joined set's members'."""
    synth = {Path(_option(c, "--out")).name: int(_option(c, "--train-frames")) for c in _mpf6d_commands(stdout, "synth")}
    if set_name in synth:
        return synth[set_name]
    members = [line.split()[3].split("/")[-3] for line in stdout.splitlines()
               if line.startswith("+ # link ") and line.split()[5].split("/")[-3] == set_name]
    assert members, set_name
    return sum(synth[m] for m in members)


@pytest.mark.parametrize("name", RECIPE_NAMES)
def test_last_stage_and_export_are_the_shipped_config(name, tmp_path):
    """The recipe's last training stage (its YAML with the script's values) plus the export's settings give
    exactly the config stored in checkpoints/NAME.pt, and its run length the checkpoint's steps."""
    from mpf6d.checkpoint import load_checkpoint
    from mpf6d.config import config_differences, config_to_dict, load_config, with_defaults
    from mpf6d.configtools import merge, parse_overrides
    from mpf6d.training.config import TrainConfig
    from mpf6d.training.sampler import ShardedBatchSampler

    r = _recipe(name, tmp_path / "run", RECIPE_DRY_RUN="1", RECIPE_STAGES=" ".join(RECIPE_INFO[name]["stages"]))
    assert r.returncode == 0, r.stderr
    trains = [a for a in _mpf6d_commands(r.stdout, "train") if "--resume" not in a]
    last = trains[-1]
    (export,) = _mpf6d_commands(r.stdout, "export")[-1:]
    assert _option(export, "--checkpoint") == str(Path(_option(last, "--out")) / "last.pt")
    cfg = config_to_dict(load_config(_option(last, "--config"), _sets(last)))
    rebuilt = merge(cfg, parse_overrides(_sets(export)))
    shipped = load_checkpoint(ROOT / "checkpoints" / f"{name}.pt")
    diffs = config_differences(with_defaults(shipped.config), with_defaults(rebuilt))
    assert diffs == [], f"recipes/{name} differs from checkpoints/{name}.pt (shipped, recipe): {diffs}"

    # its length: the shipped checkpoint's steps (the model size, lr, batch and the rest compared above)
    train = cfg["train"]
    frames = _frames(r.stdout, Path(_option(last, "--data")).name)
    if _option(last, "--val-split") == "heldout":
        frames -= max(1, int(round(train.get("val_holdout", TrainConfig.val_holdout) * frames)))
    steps = train["epochs"] * ShardedBatchSampler.batches_per_epoch(frames, train["batch_size"], 1)
    if train["max_steps"] is not None:
        steps = min(steps, train["max_steps"])
    assert steps == shipped.step, (steps, shipped.step)
    assert train["epochs"] == shipped.epoch
