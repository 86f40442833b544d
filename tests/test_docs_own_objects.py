"""A newcomer's path from docs/own_objects.md: mesh → synth → check → train a few steps → predict.

The test extracts the first ``bash`` block of the doc and runs its lines exactly as written (in a
temporary folder holding a mesh the test makes), so the doc cannot drift from the commands.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

DOC = Path(__file__).resolve().parent.parent / "docs" / "own_objects.md"


def _doc_commands() -> list[str]:
    block = re.search(r"```bash\n(.*?)```", DOC.read_text(), re.S)
    assert block, "docs/own_objects.md lost its bash block"
    return [ln for ln in block.group(1).splitlines() if ln.strip() and not ln.startswith("#")]


def _write_mesh(folder: Path) -> None:
    """An L-shaped, two-coloured bracket in millimetres (asymmetric), as a user's CAD export would be."""
    folder.mkdir()
    a = trimesh.creation.box(extents=(120.0, 60.0, 30.0))
    b = trimesh.creation.box(extents=(30.0, 60.0, 70.0))
    b.apply_translation((45.0, 0.0, 50.0))
    a.visual.vertex_colors = np.tile([200, 80, 30, 255], (len(a.vertices), 1))
    b.visual.vertex_colors = np.tile([30, 90, 200, 255], (len(b.vertices), 1))
    trimesh.util.concatenate([a, b]).export(folder / "bracket.ply")


def test_own_mesh_to_predictions_with_the_documented_commands(tmp_path):
    _write_mesh(tmp_path / "my_meshes")
    bindir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}"}
    for line in _doc_commands():
        argv = shlex.split(line)
        assert argv[0] == "mpf6d"
        proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"`{line}` failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        assert "Traceback" not in proc.stderr
    assert (tmp_path / "my_data" / "models" / "models_info.json").is_file()
    assert (tmp_path / "my_run" / "last.pt").is_file() and (tmp_path / "my_run" / "config.yaml").is_file()
    poses = sorted((tmp_path / "my_predictions").rglob("*.json"))
    assert poses, "predict wrote no poses.json"
    doc = json.loads(poses[0].read_text())
    assert isinstance(doc, (dict, list))
    assert sorted((tmp_path / "my_predictions").rglob("*.png")), "predict wrote no overlay"
