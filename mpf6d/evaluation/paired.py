"""Two evaluations compared on the same test instances: who gets which instance right.

An ``mpf6d eval --protocol linemod`` folder's ``errors.csv`` (:func:`~mpf6d.evaluation.report.write_instance_errors`)
says for every ground-truth instance whether its pose counted correct (ADD(-S) < 0.1 d). Two evaluations of
the same test frames (two models, or one model with and without depth refinement) then differ only on the
instances one gets right and the other misses; the instances both get right, or both miss, say nothing of
the difference. This module

* reads those per-instance outcomes (:func:`correct_by_instance`),
* counts the discordant instances (:func:`discordant`: ``mended``, ``lost``),
* tests them with the exact two-sided sign test (:func:`sign_test_p`; McNemar's exact test) and says which
  way a difference goes at a significance level (:func:`paired_verdict`),
* and writes outcomes as a short bit string over a shared instance list, so that a results file can carry
  them and be paired again without the evaluation folder (:func:`encode_outcomes`, :func:`decode_outcomes`).

The test is over the test frames, not over training seeds: two models of one seed each that differ
significantly here may still be within the spread of their training seeds.
"""
from __future__ import annotations

import csv
import hashlib
from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path
from typing import TypedDict

#: the per-instance file of an ``mpf6d eval`` folder
ERRORS_CSV = "errors.csv"
#: the significance level of :func:`paired_verdict`
PAIRED_ALPHA = 0.05

#: one test instance: (scene_id, im_id, obj_id, rank), the ids as ``errors.csv`` writes them (text) and the
#: rank telling apart several instances of one object in one frame (0 for the first row of that object)
InstanceKey = tuple[str, str, str, int]
#: instance -> counted correct
Outcomes = dict[InstanceKey, bool]

_KEY_COLUMNS = ("scene_id", "im_id", "obj_id")


class PairedTest(TypedDict):
    """:func:`paired_test`'s result (as a results file stores it)."""

    instances: int  # test instances both evaluations scored
    mended: int  # instances the other gets right and the base misses
    lost: int  # instances the base gets right and the other misses
    p: float  # exact two-sided sign test of mended against lost (1.0 without a discordant instance)


class EncodedOutcomes(TypedDict):
    """:func:`encode_outcomes`'s form of :data:`Outcomes`."""

    instances: str  # digest of the sorted instance list (:func:`instances_digest`), a key of the shared lists
    correct: str  # one "1" (correct) or "0" per instance of that list, in its order


# ------------------------------------------------------------------------------------------- reading outcomes
def read_outcomes(path: str | Path) -> Outcomes | None:
    """The per-instance outcomes of one ``errors.csv`` file: :data:`InstanceKey` -> its ``correct`` cell is 1.

    A lost instance (no estimate) is a row with ``correct`` 0, so it counts as a miss. None when the file has
    no ``correct`` column (a protocol other than ``linemod``: nothing to pair)."""
    out: Outcomes = {}
    seen: dict[tuple[str, str, str], int] = {}
    with Path(path).open(newline="") as f:
        rows = csv.DictReader(f)
        if not {*_KEY_COLUMNS, "correct"} <= set(rows.fieldnames or ()):
            return None
        for row in rows:
            frame_obj = (row["scene_id"], row["im_id"], row["obj_id"])
            rank = seen[frame_obj] = seen.get(frame_obj, -1) + 1
            out[(*frame_obj, rank)] = row["correct"] == "1"
    return out


def correct_by_instance(eval_dir: str | Path) -> Outcomes | None:
    """The per-instance outcomes of an ``mpf6d eval`` folder (its :data:`ERRORS_CSV`, :func:`read_outcomes`);
    None when the folder has no such file or the file has no ``correct`` column."""
    path = Path(eval_dir) / ERRORS_CSV
    return read_outcomes(path) if path.is_file() else None


# ------------------------------------------------------------------------------------------- the paired test
def discordant(base: Mapping[InstanceKey, bool], other: Mapping[InstanceKey, bool]) -> tuple[int, int]:
    """(mended, lost): the instances ``other`` gets right and ``base`` misses, and the reverse.

    Raises ValueError when the two were not scored on the same instances."""
    if base.keys() != other.keys():
        raise ValueError(f"not the same test instances ({len(base)} against {len(other)}; "
                         f"{len(base.keys() ^ other.keys())} in one only)")
    mended = sum(other[k] and not base[k] for k in base)
    lost = sum(base[k] and not other[k] for k in base)
    return mended, lost


def sign_test_p(mended: int, lost: int) -> float:
    """The exact two-sided sign test's p-value of ``mended`` against ``lost`` discordant instances.

    Under the null hypothesis each discordant instance goes either way with probability 1/2, so the smaller
    count K of the two among N = mended + lost is Binomial(N, 1/2) at or below its value with probability
    P = sum_{i <= K} C(N, i) / 2^N; the two-sided p is min(1, 2 P) (1.0 for N = 0). Computed with integers,
    exact up to the final rounding to a float (a p below ~1e-308 reads 0.0)."""
    if mended < 0 or lost < 0:
        raise ValueError(f"counts must be >= 0, got mended {mended}, lost {lost}")
    n, k = mended + lost, min(mended, lost)
    if n == 0 or mended == lost:
        return 1.0
    tail, term = 0, 1  # term: C(n, i)
    for i in range(k + 1):
        tail += term
        term = term * (n - i) // (i + 1)
    return float(min(Fraction(1), Fraction(2 * tail, 2 ** n)))


def paired_test(base: Mapping[InstanceKey, bool], other: Mapping[InstanceKey, bool]) -> PairedTest:
    """``other`` against ``base`` on the same test instances (:func:`correct_by_instance` of each): the
    instance count, :func:`discordant`'s mended and lost, and :func:`sign_test_p` of them.

    Raises ValueError when the two were not scored on the same instances."""
    mended, lost = discordant(base, other)
    return {"instances": len(base), "mended": mended, "lost": lost, "p": sign_test_p(mended, lost)}


def paired_verdict(t: Mapping, alpha: float = PAIRED_ALPHA) -> str:
    """Where the other evaluation of a :func:`paired_test` stands against its base: ``"ahead of"`` (more
    mended than lost at p < ``alpha``), ``"behind"`` (more lost), else ``"tied with"``."""
    if t["p"] >= alpha:
        return "tied with"
    return "ahead of" if t["mended"] > t["lost"] else "behind"


# ------------------------------------------------------------------------------------------------ encoding
def instance_label(key: InstanceKey) -> str:
    """An instance as a results file lists it: ``"scene_id/im_id/obj_id/rank"``."""
    return "/".join(str(v) for v in key)


def parse_instance_label(label: str) -> InstanceKey:
    """:func:`instance_label` back to an :data:`InstanceKey`; ValueError for another form."""
    scene, im, obj, rank = label.split("/")
    return scene, im, obj, int(rank)


def instances_digest(labels: list[str]) -> str:
    """A sorted instance list's name among a results file's lists: the first 16 hex digits of the SHA-256
    of its labels joined by newlines."""
    return hashlib.sha256("\n".join(labels).encode()).hexdigest()[:16]


def encode_outcomes(outcomes: Mapping[InstanceKey, bool], lists: dict[str, list[str]]) -> EncodedOutcomes:
    """``outcomes`` as a bit string over its instances sorted; the instance list goes into ``lists`` (digest
    -> labels, :func:`instances_digest`), which a results file writes once for every outcome set over the
    same instances."""
    order = sorted(outcomes)
    labels = [instance_label(k) for k in order]
    digest = instances_digest(labels)
    lists.setdefault(digest, labels)
    return {"instances": digest, "correct": "".join("1" if outcomes[k] else "0" for k in order)}


def decode_outcomes(encoded: Mapping, lists: Mapping[str, list[str]]) -> Outcomes | None:
    """:func:`encode_outcomes` back to :data:`Outcomes`; None when ``lists`` lacks its instance list, the list
    and the bit string differ in length, or a label is not of :func:`instance_label`'s form."""
    labels = lists.get(encoded["instances"])
    bits = encoded["correct"]
    if labels is None or len(labels) != len(bits):
        return None
    try:
        return {parse_instance_label(s): bit == "1" for s, bit in zip(labels, bits)}
    except ValueError:
        return None
