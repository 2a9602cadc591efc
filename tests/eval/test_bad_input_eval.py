"""Bad input to the metric (bev2pr.eval): descriptors, ids, k and the retrieval ground truth.

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
import numpy as np
import pytest
import torch

from bev2pr.eval import RecallAtK, RetrievalGroundTruth


@pytest.fixture
def metric():
    gt = RetrievalGroundTruth(scene=np.array([0, 1, 2, 3]), split=np.zeros(4, np.int64),
                              difficulty=np.array(["easy"] * 4), positives=np.array([[0, 1], [1, 0]]))
    return RecallAtK(gt)


@pytest.mark.parametrize("bad,count", [(float("nan"), 1), (float("inf"), 1), (-float("inf"), 1)])
def test_non_finite_descriptors_refused(metric, bad, count):
    desc = torch.randn(4, 8)
    desc[2, 3] = bad
    with pytest.raises(ValueError, match=rf"descriptors hold {count} NaN or infinite values in 1 of 4 rows "
                                         r"\(sample ids \[2\]\)"):
        metric.update(desc, torch.arange(4))


@pytest.mark.parametrize("desc,ids,error,message", [
    (torch.randn(4, 8), torch.arange(4).float(), TypeError, "ids must be an integer tensor"),
    (torch.randn(4, 8), torch.ones(4, dtype=torch.bool), TypeError, "ids must be an integer tensor"),
    (torch.ones(4, 8, dtype=torch.long), torch.arange(4), TypeError, "descriptors must be floating point"),
    (np.zeros((4, 8)), torch.arange(4), TypeError, "update expects tensors"),
    (torch.randn(4, 8), torch.arange(3), ValueError, r"descriptors \(B, D\) and ids \(B,\)"),
    (torch.randn(4, 8), torch.tensor([0, 1, 2, 9]), ValueError, r"sample ids must lie in \[0, 4\)"),
])
def test_metric_input_types(metric, desc, ids, error, message):
    with pytest.raises(error, match=message):
        metric.update(desc, ids)


def test_descriptor_length_and_k(metric):
    metric.update(torch.randn(2, 8), torch.arange(2))
    with pytest.raises(ValueError, match="descriptors must keep one positive length D across updates; got D = 4 after "
                                         "D = 8"):
        metric.update(torch.randn(2, 4), torch.arange(2, 4))
    metric.reset()
    metric.update(torch.randn(2, 4), torch.arange(2))  # a reset starts afresh
    with pytest.raises(ValueError, match="got D = 0"):
        RecallAtK(metric.gt).update(torch.zeros(2, 0), torch.arange(2))
    for k in [(2.7,), (0,), (), (True,)]:
        with pytest.raises(ValueError, match="k must be positive integers"):
            RecallAtK(metric.gt, k=k)


def test_huge_k_is_recall_at_all(metric):
    desc = torch.tensor([[0.0], [0.1], [5.0], [9.0]])
    metric.update(desc, torch.arange(4))
    out = RecallAtK(metric.gt, k=(1, 10 ** 9))
    out.update(desc, torch.arange(4))
    res = out.compute()
    assert res["recall@1000000000"] == 100.0 and res["recall@1"] == 100.0


def test_metric_needs_ground_truth():
    with pytest.raises(TypeError, match="RecallAtK needs a RetrievalGroundTruth or a VPRIndex, got NoneType"):
        RecallAtK(None)


def test_ground_truth_checked():
    with pytest.raises(ValueError, match=r"positives name sample ids outside \[0, 2\)"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(2), difficulty=np.array(["easy"] * 2),
                             positives=np.array([[0, 5]]))
    with pytest.raises(ValueError, match="RetrievalGroundTruth.condition holds 'dusk'; valid: day, night"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(2), difficulty=np.array(["easy"] * 2),
                             positives=np.zeros((0, 2), np.int64), condition=np.array(["day", "dusk"]))
    with pytest.raises(ValueError, match=r"positives pair samples of one scene \(e\.g\. 0 and 0\)"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(2), difficulty=np.array(["easy"] * 2),
                             positives=np.array([[0, 0]]))
    with pytest.raises(ValueError, match="positives pair samples of one scene"):
        RetrievalGroundTruth(scene=np.array([0, 0, 1]), split=np.zeros(3), difficulty=np.array(["easy"] * 3),
                             positives=np.array([[0, 1]]))
    with pytest.raises(ValueError, match="split has 3 entries but scene has 2"):
        RetrievalGroundTruth(scene=np.array([0, 1]), split=np.zeros(3), difficulty=np.array(["easy"] * 2),
                             positives=np.zeros((0, 2), np.int64))
