"""The embedded default objects: six procedurally built, vertex-coloured objects of LineMOD-like size.

Built by code (no data files), so every user, the demo and the tests have objects to train on. They
are made to be easy to tell apart and to estimate a pose for: each has a distinct dominant colour,
strongly asymmetric shape and colour patterns (five of them have no rotational symmetry at all), and one,
the can, is rotationally symmetric about its z axis (a BOP continuous symmetry) so that ADD-S is
exercised. The z axis of every object points up when it stands on a table; models are centred on their
bounding box. Lengths in metres.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpf6d.render import primitives as P
from mpf6d.render.mesh import RenderMesh, models_info_entry, write_bop_ply

ORANGE, BLACK, SILVER, BLUE, YELLOW = (1.0, 0.55, 0.1), (0.08, 0.08, 0.08), (0.75, 0.75, 0.78), (0.1, 0.3, 0.9), (
    1.0, 0.9, 0.1)
GREEN, WHITE, RED, PURPLE, CYAN, MAGENTA = (0.1, 0.7, 0.2), (0.95, 0.95, 0.95), (0.85, 0.1, 0.1), (0.5, 0.15, 0.7), (
    0.1, 0.8, 0.85), (0.9, 0.1, 0.6)


@dataclass
class DefaultObject:
    """One default object: BOP id, name, mesh (metres) and BOP symmetry entries (mm)."""

    obj_id: int
    name: str
    mesh: RenderMesh
    symmetries: dict = field(default_factory=dict)


def _drill() -> P.Part:
    body = P.box((0.13, 0.05, 0.065), (0.0, 0, 0.05), P.stripes(ORANGE, BLACK, 0, 0.04))
    handle = P.transform(P.box((0.04, 0.045, 0.1), (0, 0, 0), P.solid(BLACK)), P.rot("y", -15), (-0.03, 0, -0.03))
    battery = P.box((0.075, 0.06, 0.03), (-0.035, 0, -0.085), P.dots(BLUE, YELLOW, 0.02, 0.006))
    nozzle = P.transform(P.merge(P.cylinder(0.012, 0.05, (0, 0, 0), P.solid(SILVER), radius_top=0.006)),
                         P.rot("y", 90), (0.09, 0, 0.05))
    trigger = P.box((0.012, 0.02, 0.02), (0.0, 0, 0.0), P.solid(RED))
    return P.merge([body, handle, battery, nozzle, trigger])


def _bracket() -> P.Part:
    base = P.box((0.16, 0.05, 0.022), (0.0, 0, -0.04), P.checker(GREEN, WHITE, 0.02))
    upright = P.box((0.025, 0.05, 0.085), (-0.0675, 0, 0.0135), P.stripes(WHITE, RED, 2, 0.025))
    knob = P.merge(P.cylinder(0.012, 0.02, (0.05, 0.0, -0.019), P.solid(BLACK)))
    return P.merge([base, upright, knob])


def _mug() -> P.Part:
    logo_side = P.patch(P.stripes(BLUE, WHITE, 2, 0.03), YELLOW, (0.0, -0.04, 0.01), 0.022)
    body = P.cylinder(0.04, 0.1, (0, 0, 0), logo_side, cap_colors=(P.solid(BLUE), P.solid(BLACK)))
    handle = P.torus(0.028, 0.008, (0.045, 0, 0), P.solid(RED), axis="y")
    return P.merge(body + [handle])


def _duck() -> P.Part:
    wing = P.patch(P.solid(YELLOW), CYAN, (-0.005, 0.035, 0.0), 0.025)  # a wing mark on one side only
    body = P.ellipsoid((0.055, 0.038, 0.032), (0, 0, -0.015), wing)
    head = P.ellipsoid((0.025, 0.025, 0.025), (0.035, 0, 0.035),
                       P.patch(P.patch(P.solid(YELLOW), BLACK, (0.05, 0.018, 0.045), 0.007), BLACK,
                               (0.05, -0.018, 0.045), 0.007))
    beak = P.transform(P.merge(P.cylinder(0.012, 0.03, (0, 0, 0), P.solid(ORANGE), radius_top=0.002)),
                       P.rot("y", 90), (0.068, 0, 0.03))
    tail = P.transform(P.merge(P.cylinder(0.015, 0.025, (0, 0, 0), P.solid(PURPLE), radius_top=0.003)),
                       P.rot("y", -60), (-0.06, 0, 0.0))
    return P.merge([body, head, beak, tail])


def _stairs() -> P.Part:
    s1 = P.box((0.14, 0.065, 0.03), (0, 0, -0.035), P.dots(RED, WHITE, 0.02, 0.005))
    s2 = P.box((0.095, 0.065, 0.03), (-0.0225, 0, -0.005), P.solid(PURPLE))
    s3 = P.box((0.045, 0.065, 0.03), (-0.0475, 0, 0.025), P.stripes(CYAN, BLACK, 1, 0.02))
    peg = P.merge(P.cylinder(0.01, 0.03, (0.045, 0.015, -0.005), P.solid(YELLOW)))
    return P.merge([s1, s2, s3, peg])


def _can() -> P.Part:
    # bands across z only: colour and shape are both invariant under any turn about z
    side = P.stripes(MAGENTA, WHITE, 2, 0.03)
    return P.merge(P.cylinder(0.035, 0.12, (0, 0, 0), side, step=0.006,
                              cap_colors=(P.solid(RED), P.solid(SILVER))))


_BUILDERS = (
    (1, "drill", _drill, {}),
    (2, "bracket", _bracket, {}),
    (3, "mug", _mug, {}),
    (4, "duck", _duck, {}),
    (5, "stairs", _stairs, {}),
    (6, "can", _can, {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}),
)


def _centred(part: P.Part) -> P.Part:
    c = (part.vertices.min(0) + part.vertices.max(0)) / 2
    return P.Part(part.vertices - c, part.faces, part.normals, part.colors)


def default_objects() -> list[DefaultObject]:
    """The default objects, ids 1–6: drill, bracket, mug, duck, stairs, can (symmetric about z)."""
    out = []
    for obj_id, name, build, sym in _BUILDERS:
        part = build()
        part = _centred(part) if name != "can" else part  # the can is built centred on its symmetry axis
        out.append(DefaultObject(obj_id, name, RenderMesh.from_part(part, name), sym))
    return out


def write_default_models(out_dir: str | Path) -> list[Path]:
    """Write the default objects as a BOP models folder: ``obj_00000K.ply`` (mm) and ``models_info.json``.

    Returns the PLY paths.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    info, paths = {}, []
    for obj in default_objects():
        path = out_dir / f"obj_{obj.obj_id:06d}.ply"
        write_bop_ply(obj.mesh, path)
        info[str(obj.obj_id)] = models_info_entry(obj.mesh, obj.symmetries, name=obj.name)
        paths.append(path)
    (out_dir / "models_info.json").write_text(json.dumps(info, indent=2))
    return paths


def default_object_names() -> dict[int, str]:
    """obj_id → name of the default objects."""
    return {obj_id: name for obj_id, name, _, _ in _BUILDERS}


def symmetry_transforms_mm(symmetries: dict) -> np.ndarray:
    """The BOP discrete symmetries ``(S, 4, 4)`` (mm) of a symmetry dict (none → empty)."""
    mats = [np.asarray(m, float).reshape(4, 4) for m in symmetries.get("symmetries_discrete", [])]
    return np.stack(mats) if mats else np.zeros((0, 4, 4))
