"""`EgoPHI.prepare` and the CUDA-graph predict (`learn.model.cuda_graph`)."""

import pytest
import torch

from egophi.learn.model.config import model_config
from egophi.learn.model.cuda_graph import GraphedForward, GraphedForwards, signature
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


def _same_signature(like: dict, seed: int) -> dict:
    """A synthetic batch of `like`'s shapes with new values (seed) and `like`'s edges (the
    edges are part of a graph's signature; `synthetic_batch` draws them per seed)."""
    device = like["image"].device
    b = synthetic_batch(like["image"].shape[0], object_verts=like["obj_template"].shape[1],
                        hand_verts=like["left_verts"].shape[1], device=device, seed=seed)
    return dict(b, edges=like["edges"])


def test_new_values_keep_the_signature():
    first = synthetic_batch(2, object_verts=60, hand_verts=40, seed=0)
    other = _same_signature(first, 7)
    assert signature(other) == signature(first)
    assert not torch.equal(other["image"], first["image"])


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
    first = synthetic_batch(1, object_verts=60, hand_verts=40, device="cuda", seed=1)
    for seed in (1, 2):  # same signature, new values: one capture, replayed on fresh inputs
        batch = _same_signature(first, seed)
        with torch.no_grad(), torch.autocast("cuda", dtype=amp or torch.float32,
                                             enabled=amp is not None):
            ref = model(batch)
        got = graphs(batch)
        for x, y in zip(_flat(ref), _flat(got), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert len(graphs.graphs) == 1
    with pytest.raises(ValueError, match="differs"):
        next(iter(graphs.graphs.values()))(dict(batch, left_valid=torch.tensor([False]).cuda()))


def test_graphed_train_step_refusals():
    from egophi.learn.model.cuda_graph import GraphedTrainStep

    model = EgoPHI(model_config("tiny"))
    batch = synthetic_batch(1, object_verts=60, hand_verts=40)
    opt = torch.optim.AdamW(model.parameters())
    with pytest.raises(ValueError, match="CUDA"):
        GraphedTrainStep(model, opt, batch, lambda out, b: out["object"]["force"].sum())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_graphed_train_step_matches_eager_steps():
    """Replayed training steps give the same losses and weights as eager steps (fp32)."""
    from egophi.learn.model.config import loss_config
    from egophi.learn.model.cuda_graph import GraphedTrainStep
    from egophi.learn.model.losses import compute_losses

    cfg = loss_config("paper")

    def loss_fn(out, b):
        return compute_losses(out, b, cfg)[0]

    torch.manual_seed(0)
    eager = EgoPHI(model_config("tiny")).cuda().train()
    graphed = EgoPHI(model_config("tiny")).cuda().train()
    graphed.load_state_dict(eager.state_dict())
    start = torch.cat([p.detach().flatten().clone() for p in eager.parameters()])
    first = synthetic_batch(2, object_verts=60, hand_verts=40, device="cuda", seed=0)
    batches = [_same_signature(first, s) for s in range(5)]
    opt_e = torch.optim.AdamW(eager.parameters(), lr=1e-3, fused=True, capturable=True)
    opt_g = torch.optim.AdamW(graphed.parameters(), lr=1e-3, fused=True, capturable=True)
    step = GraphedTrainStep(graphed, opt_g, batches[0], loss_fn, None, warmup=1)
    losses = []
    for b in batches:
        opt_e.zero_grad(set_to_none=True)
        loss = loss_fn(eager(b), b)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(eager.parameters(), 1.0)
        opt_e.step()
        losses.append(float(loss))
    # the warm-up step trained on batches[0]; the replays train on the rest
    replayed = [float(step(b)) for b in batches[1:]]
    assert replayed == pytest.approx(losses[1:], rel=1e-4, abs=1e-5)
    # The weights are compared through the whole update, not element by element: the backward's
    # scatter-adds are not deterministic, and Adam turns a last-bit gradient difference of a
    # parameter whose gradient is ~0 into up to lr per step. A replay that skipped a step, read
    # stale inputs or missed the optimizer would differ by the order of the update itself.
    w_e = torch.cat([p.detach().flatten() for p in eager.parameters()])
    w_g = torch.cat([p.detach().flatten() for p in graphed.parameters()])
    assert float((w_g - w_e).norm() / (w_e - start).norm()) < 1e-2


def test_capture_warms_up_on_a_side_stream_then_captures_once(monkeypatch):
    """`capture`'s order of events with stand-ins for the CUDA stream and graph API (the real
    ones need a GPU; the gpu tests run them): `before` then `run` per warm-up call on the side
    stream, the current stream waits for it, then `before` and one `run` inside the capture,
    whose output is returned with the graph."""
    import contextlib

    from egophi.learn.model import cuda_graph

    events = []
    where = ["main"]

    class Stream:
        def __init__(self, name):
            self.name = name

        def wait_stream(self, other):
            events.append(f"{self.name} waits {other.name}")

    current = Stream("main")

    @contextlib.contextmanager
    def on(stream):
        where.append(stream.name)
        yield
        where.pop()

    class Graph:
        pass

    @contextlib.contextmanager
    def graph(g):
        events.append("capture begins")
        where.append("capture")
        yield
        where.pop()
        events.append("capture ends")

    monkeypatch.setattr(torch.cuda, "Stream", lambda device: Stream("side"))
    monkeypatch.setattr(torch.cuda, "current_stream", lambda device: current)
    monkeypatch.setattr(torch.cuda, "stream", on)
    monkeypatch.setattr(torch.cuda, "CUDAGraph", Graph)
    monkeypatch.setattr(torch.cuda, "graph", graph)
    calls = []

    def run():
        calls.append(where[-1])
        events.append(f"run on {where[-1]}")
        return len(calls)

    g, out = cuda_graph.capture("cuda:0", run, warmup=2,
                                before=lambda: events.append(f"before on {where[-1]}"))
    assert isinstance(g, Graph) and out == 3
    assert events == ["side waits main", "before on side", "run on side", "before on side",
                      "run on side", "main waits side", "before on main", "capture begins",
                      "run on capture", "capture ends"]
    events.clear()
    calls.clear()
    _, out = cuda_graph.capture("cuda:0", run, warmup=0)  # at least one warm-up call
    assert out == 2 and calls == ["side", "capture"]
    assert "before on side" not in events
