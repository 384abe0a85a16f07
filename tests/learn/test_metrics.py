"""Metrics against hand-computed values; baselines on tiny geometric cases."""

import numpy as np
import pytest
import trimesh

from egophi.learn.data.dataset import DatasetStats
from egophi.learn.evaluate.baselines import ProximityParams, constant_prediction, proximity_frame
from egophi.learn.model.metrics import (
    MetricAccumulator,
    contact_scores,
    dynamic_threshold,
    format_table,
    masked_errors,
    mpv_mm,
    volumetric_iou,
)


def test_contact_scores_by_hand():
    # Predicted {0, 2} (0.3 itself is not above the threshold); truth {0, 1}: tp 1, fp 1, fn 1.
    p, r, f1, iou = contact_scores(np.array([0.9, 0.2, 0.4, 0.3]), np.array([1, 1, 0, 0]), 0.3)
    assert (p, r, f1) == pytest.approx((0.5, 0.5, 0.5))
    assert iou == pytest.approx(1 / 3)
    # Nothing predicted: precision is 0 by convention (sklearn zero_division=0).
    assert contact_scores(np.zeros(3), np.array([1, 0, 0]), 0.3) == pytest.approx([0, 0, 0, 0])


def test_dynamic_object_threshold():
    pred = np.array([0.1, 0.9, 0.5, 0.6])
    assert dynamic_threshold(pred) == pytest.approx(0.1 + 0.55 * 0.8)  # 0.54
    acc = MetricAccumulator({"left": 1, "right": 1, "object": 1})
    gt = np.array([0, 1, 1, 0])
    acc.add("object", pred[None], np.zeros((1, 4)), gt[None], np.zeros((1, 4)))
    # Above 0.54: {1, 3}; truth {1, 2} -> P = R = 0.5.
    c = acc.summary()["object_contact"]
    assert (c["precision"], c["recall"], c["frames"]) == pytest.approx((0.5, 0.5, 1))


def test_force_errors_and_viou():
    pred, gt = np.array([1.0, 2.0, 0.5, 0.0]), np.array([2.0, 2.0, 0.0, 1.0])
    mae, rmse = masked_errors(pred, gt, np.array([True, True, False, False]))
    assert (mae, rmse) == pytest.approx((0.5, np.sqrt(0.5)))
    assert volumetric_iou(pred, gt) == pytest.approx((1 + 2 + 0 + 0) / (2 + 2 + 0.5 + 1), rel=1e-6)
    assert volumetric_iou(np.zeros(3), np.zeros(3)) == 0.0
    assert masked_errors(pred, gt, np.zeros(4, bool)) is None


def test_accumulator_pools_hands_and_skips_empty_frames():
    scale = {"left": 10.0, "right": 20.0, "object": 5.0}
    acc = MetricAccumulator(scale)
    # left: frame 0 has contact on vertex 0, frame 1 none (skipped everywhere).
    acc.add("left", np.array([[0.8, 0.1], [0.9, 0.9]]), np.array([[0.5, 0.0], [0.3, 0.3]]),
            np.array([[1, 0], [0, 0]]), np.array([[1.0, 0.0], [0.0, 0.0]]))
    # right: one frame, contact on both vertices, only vertex 1 predicted.
    acc.add("right", np.array([[0.1, 0.7]]), np.array([[0.0, 0.2]]),
            np.array([[1, 1]]), np.array([[0.5, 0.5]]))
    s = acc.summary()
    hc = s["hand_contact"]
    assert hc["frames"] == 2
    assert hc["precision"] == pytest.approx((1.0 + 1.0) / 2)
    assert hc["recall"] == pytest.approx((1.0 + 0.5) / 2)
    assert hc["iou"] == pytest.approx((1.0 + 0.5) / 2)
    hf = s["hand_force"]
    # left frame 0: |0.5-1.0| * 10 N = 5 N; right: mean(|0-0.5|, |0.2-0.5|) * 20 N = 8 N.
    assert hf["frames"] == 2 and hf["mae_n"] == pytest.approx((5.0 + 8.0) / 2)
    assert hf["rmse_n"] == pytest.approx((5.0 + 20 * np.sqrt((0.25 + 0.09) / 2)) / 2)
    assert hf["mae_x100"] == pytest.approx((50.0 + 40.0) / 2)
    assert hf["viou"] == pytest.approx((0.5 / 1.0 + 0.2 / 1.0) / 2)
    assert s["object_contact"]["frames"] == 0 and s["object_contact"]["f1"] is None
    table = format_table({"model": s})
    assert "hand force" in table and "model" in table


def test_mpv_per_iteration():
    gt = np.zeros((2, 3, 3))
    it0, it1 = gt + np.array([0.003, 0.004, 0.0]), gt + np.array([0.001, 0.0, 0.0])
    acc = MetricAccumulator({"left": 1, "right": 1, "object": 1})
    acc.add_pose([it0, it1], gt)
    assert acc.summary()["mpv_mm"] == pytest.approx([5.0, 1.0])
    assert mpv_mm(it0, gt) == pytest.approx([5.0, 5.0])


def test_proximity_baseline_law():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))  # faces at +-0.05 m
    hand = trimesh.creation.icosphere(subdivisions=0, radius=0.001)
    params = ProximityParams()
    # Left hand: centre 1 mm above the +z face (vertices at 0..2 mm); right hand far away.
    left = np.asarray(hand.vertices) + [0.0, 0.0, 0.051]
    right = np.asarray(hand.vertices) + [0.0, 0.0, 0.5]
    out = proximity_frame({"left": left, "right": right}, {"left": hand.faces, "right": hand.faces},
                          {"left": True, "right": True}, box.vertices, box.faces, params)
    s = left[:, 2] - 0.05
    expect_contact = s < params.tau
    np.testing.assert_array_equal(out["left"]["contact"] > 0, expect_contact)
    expect_force = params.stiffness * (params.zone - s) * expect_contact
    np.testing.assert_allclose(out["left"]["force"][:, 2], expect_force, rtol=1e-9)
    np.testing.assert_allclose(out["left"]["force"][:, :2], 0, atol=1e-9)
    assert not out["right"]["contact"].any()
    # Newton's third law: the object receives the opposite total force.
    np.testing.assert_allclose(out["object"]["force"].sum(0), -out["left"]["force"].sum(0), atol=1e-9)
    assert out["object"]["contact"].any()


def test_constant_baseline_is_train_mean():
    stats = DatasetStats(
        force_scale={"left": 1.0, "right": 1.0, "object": 1.0},
        hand_contact_freq={"left": np.array([0.1, 0.5]), "right": np.array([0.0, 1.0])},
        object_contact_freq={"ball": np.array([0.2, 0.3, 0.4])},
        hand_force_mean={"left": np.array([0.01, 0.2]), "right": np.array([0.0, 0.3])},
        object_force_mean={"ball": np.array([0.1, 0.1, 0.1])},
        contact_ratio={"left": 0.3, "right": 0.5, "ball": 0.3}, frames=10)
    pred = constant_prediction(stats, "ball", 2, 3)
    assert pred["left"]["contact"].shape == (2, 2) and pred["object"]["force_mag"].shape == (2, 3)
    np.testing.assert_allclose(pred["right"]["contact"][1], [0.0, 1.0])
    unseen = constant_prediction(stats, "mug", 1, 4)  # unseen object: the train objects' mean
    np.testing.assert_allclose(unseen["object"]["contact"], np.full((1, 4), 0.3))
    assert stats.ratio("object", "mug") == pytest.approx(0.3)
