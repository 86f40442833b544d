"""``mpf6d.evaluation.paired``: two evaluations of the same test instances, compared instance by instance.

The sign test's p-values below are worked out by hand: with N discordant instances and the smaller count K,
p = 2 * sum_{i <= K} C(N, i) / 2^N, capped at 1. They are dyadic fractions, so the float is exact and the
checks use ``==``."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mpf6d.evaluation.paired import (
    ERRORS_CSV,
    PAIRED_ALPHA,
    correct_by_instance,
    decode_outcomes,
    discordant,
    encode_outcomes,
    instance_label,
    instances_digest,
    paired_test,
    paired_verdict,
    parse_instance_label,
    read_outcomes,
    sign_test_p,
)
from mpf6d.evaluation.report import write_instance_errors

HEADER = ("scene_id,im_id,obj_id,name,visib_fract,found,score,add_mm,adds_mm,add_s_mm,re_deg,te_mm,threshold_mm,"
          "correct")


# ------------------------------------------------------------------------------------------------ sign test
@pytest.mark.parametrize(("mended", "lost", "p"), [
    (0, 5, 2 / 32),  # 2 * C(5, 0) / 2^5 = 0.0625
    (5, 0, 2 / 32),  # two-sided: the same either way
    (0, 6, 2 / 64),  # 0.03125
    (6, 0, 2 / 64),
    (1, 5, 2 * (1 + 6) / 64),  # 2 (C(6, 0) + C(6, 1)) / 2^6 = 0.21875
    (2, 8, 2 * (1 + 10 + 45) / 1024),  # 0.109375
    (10, 2, 2 * (1 + 12 + 66) / 4096),  # 158 / 4096 ≈ 0.0386
    (0, 60, 2 / 2 ** 60),  # exact far into the tail
])
def test_the_sign_test_gives_the_exact_two_sided_p(mended, lost, p):
    assert sign_test_p(mended, lost) == p


@pytest.mark.parametrize(("mended", "lost"), [(0, 0), (1, 1), (3, 3), (0, 1), (1, 2), (4, 5)])
def test_ties_and_near_ties_give_p_one(mended, lost):
    """No discordant instance, as many each way, or a difference of one among few: 2 P(X <= K) >= 1 (e.g.
    1 vs 2: 2 (1 + 3) / 8 = 1; 4 vs 5: the lower half of Bin(9, 1/2) is 1/2 by symmetry)."""
    assert sign_test_p(mended, lost) == 1.0


def test_a_p_below_the_smallest_float_reads_zero_and_negative_counts_are_refused():
    assert sign_test_p(0, 1100) == 0.0  # 2^-1099
    with pytest.raises(ValueError, match="counts must be >= 0"):
        sign_test_p(-1, 3)


def test_the_sign_test_agrees_with_scipys_binomial_test():
    binomtest = pytest.importorskip("scipy.stats").binomtest
    for mended, lost in ((37, 61), (120, 95), (3, 17), (250, 251)):
        assert sign_test_p(mended, lost) == pytest.approx(binomtest(mended, mended + lost, 0.5).pvalue, rel=1e-9)


# ---------------------------------------------------------------------------------------- paired test, verdict
def _keys(n: int) -> list[tuple[str, str, str, int]]:
    return [("0", str(i), "1", 0) for i in range(n)]


def test_discordant_counts_only_the_instances_the_two_disagree_on():
    keys = _keys(6)
    base = dict(zip(keys, [True, True, False, False, True, False]))
    other = dict(zip(keys, [True, False, True, True, True, False]))  # loses 1, mends 2, 3 alike
    assert discordant(base, other) == (2, 1)
    assert discordant(other, base) == (1, 2)
    assert paired_test(base, other) == {"instances": 6, "mended": 2, "lost": 1, "p": 1.0}
    with pytest.raises(ValueError, match="not the same test instances"):
        discordant(base, dict(zip(keys[:5], [True] * 5)))


def test_the_verdict_goes_the_way_of_the_difference_only_below_alpha():
    keys = _keys(10)
    base = dict.fromkeys(keys, False)
    five = base | dict.fromkeys(keys[:5], True)  # 5 mended, 0 lost: p 0.0625
    six = base | dict.fromkeys(keys[:6], True)  # 6 mended, 0 lost: p 0.03125
    assert PAIRED_ALPHA == 0.05
    assert paired_test(base, five)["p"] == 0.0625 and paired_verdict(paired_test(base, five)) == "tied with"
    assert paired_test(base, six)["p"] == 0.03125 and paired_verdict(paired_test(base, six)) == "ahead of"
    assert paired_verdict(paired_test(six, base)) == "behind"  # 0 mended, 6 lost
    assert paired_verdict(paired_test(base, five), alpha=0.1) == "ahead of"
    assert paired_verdict(paired_test(five, base), alpha=0.1) == "behind"
    assert paired_verdict({"mended": 6, "lost": 0, "p": 0.05}) == "tied with"  # p must be below alpha
    assert paired_verdict(paired_test(six, six)) == "tied with"


# ------------------------------------------------------------------------------------------ reading errors.csv
def _write_errors(eval_dir: Path, rows: list[tuple[int, int, int, int]]) -> Path:
    """An ``mpf6d eval --protocol linemod`` errors.csv, rows (scene_id, im_id, obj_id, correct)."""
    eval_dir.mkdir(parents=True, exist_ok=True)
    lines = [HEADER] + [f"{s},{im},{obj},o,0.900,1,0.5,1.0,1.0,1.0,1.0,1.0,10.0,{c}" for s, im, obj, c in rows]
    (eval_dir / ERRORS_CSV).write_text("\n".join(lines) + "\n")
    return eval_dir


def test_correct_by_instance_ranks_two_instances_of_one_object_in_one_frame(tmp_path):
    ev = _write_errors(tmp_path / "eval", [(0, 0, 1, 1), (0, 0, 5, 0), (0, 0, 1, 0), (0, 3, 1, 1), (2, 0, 1, 0)])
    assert correct_by_instance(ev) == {("0", "0", "1", 0): True, ("0", "0", "5", 0): False,
                                       ("0", "0", "1", 1): False,  # the frame's second instance of object 1
                                       ("0", "3", "1", 0): True, ("2", "0", "1", 0): False}
    assert correct_by_instance(tmp_path / "nowhere") is None


def test_two_evaluation_folders_pair_by_instance_with_the_exact_sign_test(tmp_path):
    """42 instances in frames of 3 (the third of each frame a second instance of the first's object): the other
    evaluation mends 10 and loses 2, the rest alike."""
    def write(eval_dir: Path, correct: list[int]) -> Path:
        return _write_errors(eval_dir, [(0, i // 3, (1, 5, 1)[i % 3], c) for i, c in enumerate(correct)])

    base = [1] * 20 + [0] * 10 + [1] * 2 + [0] * 10
    other = [1] * 20 + [1] * 10 + [0] * 2 + [0] * 10
    a, b = correct_by_instance(write(tmp_path / "base", base)), correct_by_instance(write(tmp_path / "other", other))
    assert len(a) == 42  # the repeated object of a frame is its own instance
    t = paired_test(a, b)
    assert t == {"instances": 42, "mended": 10, "lost": 2, "p": 158 / 4096}  # 2 (1 + 12 + 66) / 2^12
    assert paired_verdict(t) == "ahead of" and paired_verdict(paired_test(b, a)) == "behind"
    assert paired_test(a, a) == {"instances": 42, "mended": 0, "lost": 0, "p": 1.0}
    assert paired_verdict(paired_test(a, a)) == "tied with"
    short = correct_by_instance(write(tmp_path / "short", other[:39]))
    with pytest.raises(ValueError, match="not the same test instances"):
        paired_test(a, short)


def test_a_lost_instance_is_a_miss_and_another_protocols_file_is_not_paired(tmp_path):
    ev = tmp_path / "lost"
    ev.mkdir()
    (ev / ERRORS_CSV).write_text(HEADER + "\n0,0,1,o,0.900,0,,,,,,,10.0,0\n0,1,1,o,0.900,1,0.5,1,1,1,1,1,10.0,1\n")
    assert correct_by_instance(ev) == {("0", "0", "1", 0): False, ("0", "1", "1", 0): True}
    bop = tmp_path / "bop"
    bop.mkdir()
    (bop / ERRORS_CSV).write_text("scene_id,im_id,obj_id,name,found,mssd_mm\n0,0,1,o,1,2.0\n")
    assert correct_by_instance(bop) is None
    (tmp_path / "empty.csv").write_text("")
    assert read_outcomes(tmp_path / "empty.csv") is None


def test_the_package_writer_and_reader_agree(tmp_path):
    """errors.csv as ``write_instance_errors`` writes it reads back with the ids and outcomes it was given."""
    instances = {"scene_id": np.array([1, 1, 1]), "im_id": np.array([7, 7, 8]), "obj_id": np.array([2, 2, 2]),
                 "found": np.array([True, True, False]), "add_s": np.array([0.001, 0.02, np.inf]),
                 "threshold": np.array([0.01, 0.01, 0.01]), "correct": np.array([True, False, False])}
    write_instance_errors(tmp_path / ERRORS_CSV, instances, {2: "obj_000002"})
    assert correct_by_instance(tmp_path) == {("1", "7", "2", 0): True, ("1", "7", "2", 1): False,
                                             ("1", "8", "2", 0): False}


# ---------------------------------------------------------------------------------------------------- encoding
def test_outcomes_round_trip_through_their_encoding_and_json(tmp_path):
    a = correct_by_instance(_write_errors(tmp_path / "a", [(0, 0, 1, 1), (0, 0, 1, 0), (0, 1, 5, 1), (1, 0, 1, 0)]))
    b = correct_by_instance(_write_errors(tmp_path / "b", [(0, 0, 1, 0), (0, 0, 1, 1), (0, 1, 5, 0), (1, 0, 1, 1)]))
    lists: dict[str, list[str]] = {}
    ea, eb = encode_outcomes(a, lists), encode_outcomes(b, lists)
    labels = ["0/0/1/0", "0/0/1/1", "0/1/5/0", "1/0/1/0"]  # sorted
    assert lists == {instances_digest(labels): labels}  # one list for both: the same instances
    assert ea == {"instances": instances_digest(labels), "correct": "1010"}
    assert eb["correct"] == "0101"
    stored = json.loads(json.dumps({"lists": lists, "a": ea, "b": eb}))
    back_a, back_b = decode_outcomes(stored["a"], stored["lists"]), decode_outcomes(stored["b"], stored["lists"])
    assert back_a == a and back_b == b
    assert paired_test(back_a, back_b) == paired_test(a, b) == {"instances": 4, "mended": 2, "lost": 2, "p": 1.0}


def test_decoding_gives_none_for_what_does_not_fit():
    lists = {"d": ["0/0/1/0", "0/1/1/0"]}
    assert decode_outcomes({"instances": "other", "correct": "10"}, lists) is None  # no such list
    assert decode_outcomes({"instances": "d", "correct": "101"}, lists) is None  # length differs
    assert decode_outcomes({"instances": "d", "correct": "10"}, {"d": ["0/0/1", "0/1/1/0"]}) is None  # no rank
    assert decode_outcomes({"instances": "d", "correct": "10"}, {"d": ["0/0/1/x", "0/1/1/0"]}) is None
    assert decode_outcomes({"instances": "d", "correct": "01"}, lists) == {("0", "0", "1", 0): False,
                                                                          ("0", "1", "1", 0): True}


def test_instance_labels_round_trip():
    key = ("48", "1203", "15", 2)
    assert instance_label(key) == "48/1203/15/2" and parse_instance_label("48/1203/15/2") == key
    with pytest.raises(ValueError):
        parse_instance_label("48/1203/15")
    assert instances_digest(["0/0/1/0"]) != instances_digest(["0/0/1/1"])
    assert len(instances_digest([])) == 16
