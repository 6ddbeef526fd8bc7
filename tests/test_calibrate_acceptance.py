"""The logic of bench/calibrate_acceptance.py on synthetic records (no trained model needed)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from stubs import acceptance_record

_spec = importlib.util.spec_from_file_location(
    "calibrate_acceptance", Path(__file__).parents[1] / "bench" / "calibrate_acceptance.py"
)
cal = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = cal  # dataclasses look their module up
_spec.loader.exec_module(cal)


def synthetic_records(seed=0, n_real=200, n_mism=200):
    """Right poses: many inliers spread over the image; wrong poses and mismatched pairs: few, clustered."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_real):
        scene = "ab"[i % 2]
        if rng.random() < 0.8:  # right pose
            inl = int(rng.integers(25, 200))
            out.append(
                acceptance_record(
                    "matched", scene, inl, inl * 3, cov=rng.uniform(0.3, 0.9), rmse=rng.uniform(0.005, 0.08)
                )
            )
        else:  # wrong pose
            inl = int(rng.integers(4, 30))
            out.append(
                acceptance_record("matched", scene, inl, 200, cov=rng.uniform(0.05, 0.3), rmse=rng.uniform(0.2, 3.0))
            )
    for i in range(n_mism):
        inl = int(rng.integers(4, 24))
        out.append(acceptance_record("mismatched", "ab"[i % 2], inl, 200, cov=rng.uniform(0.0625, 0.25)))
    return out


def test_rule_evaluation_by_hand():
    records = [
        acceptance_record(scene="a", inl=40, n=100, cov=0.5, rmse=0.01),  # right, accepted by both rules below
        acceptance_record(scene="a", inl=8, n=100, cov=0.1, rmse=0.05),  # right, lost by the strict rule
        acceptance_record(scene="b", inl=30, n=100, cov=0.3, rmse=0.5),  # wrong pose, accepted by both
        acceptance_record(scene="b", inl=0, n=0, cov=0.0, rmse=math.inf, found=False),
        acceptance_record("mismatched", "a", inl=10, n=100, cov=0.2),
        acceptance_record("mismatched", "b", inl=35, n=100, cov=0.4),
    ]
    loose = cal.evaluate_rule(records, cal.Rule(4, 0.0, 0.0))
    # RR per scene: a = 2/2, b = 0/2 -> 0.5
    assert loose["rr"] == pytest.approx(0.5) and loose["rr_base"] == pytest.approx(0.5) and loose["rr_loss"] == 0
    assert loose["false_success_mismatched"] == pytest.approx(1.0)
    assert loose["false_success_wrong_poses"] == pytest.approx(0.5)  # 1 of the 2 wrong (the other has no pose)
    strict = cal.evaluate_rule(records, cal.Rule(12, 0.2, 0.25))
    assert strict["rr"] == pytest.approx(0.25)  # a = 1/2, b = 0/2
    assert strict["rr_loss"] == pytest.approx(0.25)
    assert strict["false_success_mismatched"] == pytest.approx(0.5)
    assert strict["wrong_among_successes"] == pytest.approx(0.5)
    # the comparisons are the Registrar's: >= passes
    assert cal.accepts([acceptance_record(inl=12, n=60, cov=0.25)], cal.Rule(12, 0.2, 0.25)).tolist() == [True]
    assert cal.accepts([acceptance_record(inl=12, n=60, cov=0.25, found=False)], cal.Rule()).tolist() == [False]


def test_choose_rule_meets_targets_on_synthetic_records():
    records = synthetic_records()
    chosen, ranked, feasible = cal.choose_rule(records)
    assert feasible
    assert chosen["false_success_mismatched"] <= 0.02 and chosen["rr_loss"] <= 0.02
    assert chosen["false_success_wrong_poses"] <= ranked[-1]["false_success_wrong_poses"]
    assert ranked[0] is chosen
    # the rule generalises to a fresh draw of the same distributions
    test = cal.evaluate_rule(synthetic_records(seed=1), cal.Rule(**chosen["rule"]))
    assert test["false_success_mismatched"] <= 0.05 and test["rr_loss"] <= 0.05
    text = cal.format_table(ranked[:5], "val")
    assert "FS mism" in text and chosen["label"] in text


def test_choose_rule_reports_infeasible():
    # mismatched pairs look exactly like right ones: no rule separates them
    records = [acceptance_record(scene="ab"[i % 2], inl=50, n=100, cov=0.5) for i in range(50)]
    records += [acceptance_record("mismatched", "ab"[i % 2], inl=50, n=100, cov=0.5) for i in range(50)]
    chosen, _, feasible = cal.choose_rule(records)
    assert not feasible and chosen["false_success_mismatched"] <= 0.02  # the bound holds: nothing is accepted
    assert chosen["rr"] == 0


def test_choose_rule_keeps_false_success_bound_when_rr_budget_cannot_be_met():
    # right poses: half look like mismatched pairs (coverage 0.25), half stand out (coverage 0.75)
    records = [acceptance_record(scene="ab"[i % 2], inl=50, n=100, cov=0.25 if i % 4 < 2 else 0.75) for i in range(40)]
    records += [acceptance_record("mismatched", "ab"[i % 2], inl=50, n=100, cov=0.25) for i in range(40)]
    chosen, _, feasible = cal.choose_rule(records)
    assert not feasible  # keeping FS <= 2 % loses half the RR
    assert chosen["false_success_mismatched"] == 0 and chosen["rr"] == pytest.approx(0.5)
    assert 0.25 < chosen["rule"]["min_inlier_coverage"] <= 0.75


def test_candidate_rules_span_every_coverage():
    coverages = {r.min_inlier_coverage for r in cal.candidate_rules(synthetic_records(), coverage_grid=4)}
    assert coverages == {k / 16 for k in range(17)}


def test_mismatch_partners():
    scenes = ["a", "a", "b", "c", "c"]
    pairs = cal.mismatch_partners(scenes, per_pair=2, seed=0)
    assert len(pairs) == 10 and all(scenes[i] != scenes[j] for i, j in pairs)
    assert pairs == cal.mismatch_partners(scenes, per_pair=2, seed=0)
    with pytest.raises(ValueError):
        cal.mismatch_partners(["a", "a"])


def test_collect_with_fake_registrar():
    def load(entry, root, cache):
        s = entry["scene_name"]
        return SimpleNamespace(
            image=np.zeros((4, 4, 3), np.uint8),
            depth=np.ones((4, 4), np.float32),
            cloud=np.full((10, 3), 1.0 if s == "a" else 5.0),
            K=np.eye(3),
            T_cam_from_cloud=np.eye(4),
            scene_name=s,
            image_file=f"{s}.png",
            cloud_file=f"{s}.npy",
        )

    class Fake:
        def register(self, image, cloud, K, depth=None):
            ok = cloud[0, 0] == 1.0  # "recognises" scene a's cloud only
            T = np.eye(4)
            T[0, 3] = 0.01 if ok else 2.0
            return SimpleNamespace(
                success=True,
                T_cam_from_cloud=T,
                num_correspondences=100,
                num_inliers=60 if ok else 9,
                inlier_coverage=0.5 if ok else 0.1,
                reason="",
            )

    entries = [{"scene_name": s} for s in ("a", "b", "a")]
    records = cal.collect(entries, ".", Fake(), "val", mismatched_per_pair=1, load=load, log=lambda s: None)
    real = [r for r in records if r["kind"] == "matched"]
    mism = [r for r in records if r["kind"] == "mismatched"]
    assert len(real) == 3 and len(mism) == 3
    assert real[0]["rmse"] == pytest.approx(0.01) and real[1]["rmse"] == pytest.approx(2.0)
    assert all(r["scene"] != r["cloud_scene"] for r in mism)
    assert all(math.isinf(r["rmse"]) for r in mism)
    row = cal.evaluate_rule(records, cal.Rule(10, 0.0, 0.0))
    assert row["rr"] == pytest.approx(0.5)  # scene a 2/2, scene b 0/1


def test_write_model_and_registrar_applies_rule(tmp_path, tiny_model_path):
    from m23d_infer.graph import read_model_info

    out = cal.write_model(tiny_model_path, tmp_path / "calibrated.onnx", cal.Rule(33, 0.25, 0.375))
    m = read_model_info(out).config.matching
    assert (m.min_inliers, m.min_inlier_ratio, m.min_inlier_coverage) == (33, 0.25, 0.375)
    assert cal._current_rule(out) == cal.Rule(33, 0.25, 0.375)
    reg = cal.open_registrar(out)
    assert reg._accept(True, "", np.ones(3, bool), 0.0) == (True, "")  # the rule is off while collecting


def test_confidence_does_not_depend_on_the_calibrated_inlier_floor(tmp_path, tiny_model_path):
    from m23d_infer import Registrar
    from m23d_infer.registrar import CONFIDENCE_HALF_INLIERS

    inliers = np.r_[np.ones(CONFIDENCE_HALF_INLIERS, bool), np.zeros(5, bool)]
    for floor in (0, 33):
        reg = Registrar(cal.write_model(tiny_model_path, tmp_path / f"floor{floor}.onnx", cal.Rule(floor, 0.0, 0.0)))
        assert reg._confidence(inliers) == pytest.approx(0.5)


def test_registrar_accept_coverage(tiny_model_path, tmp_path):
    from m23d_infer import Registrar
    from m23d_infer.registrar import inlier_coverage

    reg = Registrar(cal.write_model(tiny_model_path, tmp_path / "c.onnx", cal.Rule(2, 0.1, 0.25)))
    ok, why = reg._accept(True, "", np.ones(10, bool), 0.125)
    assert not ok and "cover" in why
    assert reg._accept(True, "", np.ones(10, bool), 0.25) == (True, "")
    px = np.array([[0, 0], [159, 159], [80, 10], [np.nan, 3]])
    assert inlier_coverage(px, np.array([True, True, True, True]), (160, 160), 4) == pytest.approx(3 / 16)
    assert inlier_coverage(px, np.zeros(4, bool), (160, 160), 4) == 0.0
