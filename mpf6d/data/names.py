"""Object names: what a person reads in reports, overlays and ``poses.json`` instead of a bare obj_id.

A BOP ``models_info.json`` entry may carry a ``"name"`` (mpf6d's synthetic data writes one: a mesh
file's stem, or the default objects' names). Without it, a dataset whose models are LineMOD's (obj_ids
1..15 with LineMOD's diameters, as in BOP's ``lm`` / ``lmo``) gets the LineMOD names; any other object
is ``obj_XXXXXX``, BOP's file stem.
"""
from __future__ import annotations

from collections.abc import Mapping

LINEMOD_NAMES = {
    1: "ape", 2: "benchvise", 3: "bowl", 4: "cam", 5: "can", 6: "cat", 7: "cup", 8: "driller",
    9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone",
}
# Diameters (mm) of the LineMOD models in BOP's lm models_info.json: with the obj_id, a fingerprint.
LINEMOD_DIAMETERS_MM = {
    1: 102.099, 2: 247.506, 3: 167.355, 4: 172.492, 5: 201.404, 6: 154.546, 7: 124.264, 8: 261.472,
    9: 108.999, 10: 164.628, 11: 175.889, 12: 145.543, 13: 278.078, 14: 282.601, 15: 212.358,
}
LINEMOD_DIAMETER_RTOL = 0.005  # same mesh, recomputed or rounded diameters agree far better than this


def default_name(obj_id: int) -> str:
    """``obj_000005``: BOP's model file stem, the name of an object nobody named."""
    return f"obj_{int(obj_id):06d}"


def linemod_names(diameters_mm: Mapping[int, float]) -> dict[int, str]:
    """LineMOD's names of a set of models (obj_id → diameter in mm) when every one of them is a LineMOD
    model by obj_id and diameter; else ``{}`` (one stranger means the ids are another dataset's)."""
    if not diameters_mm:
        return {}
    for obj_id, d in diameters_mm.items():
        ref = LINEMOD_DIAMETERS_MM.get(int(obj_id))
        if ref is None or abs(float(d) - ref) > LINEMOD_DIAMETER_RTOL * ref:
            return {}
    return {int(o): LINEMOD_NAMES[int(o)] for o in diameters_mm}


def names_from_models_info(info: Mapping[int, Mapping], known: Mapping[int, str] | None = None) -> dict[int, str]:
    """obj_id → name for the entries of a BOP ``models_info.json`` (keys as int): the entry's ``"name"``,
    else ``known`` (e.g. a synthetic dataset's manifest; a ``known`` name that is just the BOP stem does not
    count), else LineMOD's name (see the module docstring), else :func:`default_name`."""
    lm = linemod_names({o: e["diameter"] for o, e in info.items() if "diameter" in e}
                       if all("diameter" in e for e in info.values()) else {})
    known = {int(o): n for o, n in (known or {}).items() if isinstance(n, str) and n and n != default_name(o)}
    out = {}
    for obj_id, entry in info.items():
        given = entry.get("name")
        out[int(obj_id)] = (given.strip() if isinstance(given, str) and given.strip()
                            else known.get(int(obj_id)) or lm.get(int(obj_id)) or default_name(obj_id))
    return out
