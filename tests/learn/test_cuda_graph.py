"""`EgoPHI.prepare` and the CUDA-graph predict (`learn.cuda_graph`)."""

import pytest
import torch

from egophi.learn.config import model_config
from egophi.learn.cuda_graph import GraphedForward, GraphedForwards, signature
from egophi.learn.model.egophi import EgoPHI
from egophi.learn.testing import synthetic_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _flat(out):
    yield from (p["verts"] for p in out["pose"])
    for m in ("left", "right", "object"):
        yield from (out[m][k] for k in ("contact_logit", "force"))


def test_prepared_forward_is_the_forward():
    torch.manual_seed(0)
    model = EgoPHI(model_config("tiny")).eval()
    batch = synthetic_batch(2, object_verts=60, hand_verts=40, seed=3)
    batch["left_valid"] = torch.tensor([True, False])  # key masks in play
    with torch.no_grad():
        a = model(batch)
        b = model(batch, prepared=model.prepare(batch))
    for x, y in zip(_flat(a), _flat(b), strict=True):
        assert torch.equal(x, y)


def test_signature_tells_graphs_apart():
    batch = synthetic_batch(1, object_verts=60, hand_verts=40, seed=3)
    base = signature(batch)
    assert signature(dict(batch)) == base
    other = dict(batch, left_valid=torch.tensor([False]))
    assert signature(other) != base
    edges = dict(batch["edges"], object=batch["edges"]["object"].flip(1))
    assert signature(dict(batch, edges=edges)) != base
    bigger = synthetic_batch(1, object_verts=61, hand_verts=40, seed=3)
    assert signature(bigger) != base


def test_graphs_need_cuda():
    model = EgoPHI(model_config("tiny"))
    with pytest.raises(ValueError, match="CUDA"):
        GraphedForward(model, synthetic_batch(1, object_verts=60, hand_verts=40))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("amp", [None, torch.bfloat16])
def test_graph_replay_matches_eager(amp):
    torch.manual_seed(0)
    model = EgoPHI(model_config("tiny")).cuda().eval()
    graphs = GraphedForwards(model, amp)
    for seed in (1, 2):  # same signature, new values: one capture, replayed on fresh inputs
        batch = synthetic_batch(1, object_verts=60, hand_verts=40, device="cuda", seed=seed)
        with torch.no_grad(), torch.autocast("cuda", dtype=amp or torch.float32,
                                             enabled=amp is not None):
            ref = model(batch)
        got = graphs(batch)
        for x, y in zip(_flat(ref), _flat(got), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert len(graphs.graphs) == 1
    with pytest.raises(ValueError, match="differs"):
        next(iter(graphs.graphs.values()))(dict(batch, left_valid=torch.tensor([False]).cuda()))
