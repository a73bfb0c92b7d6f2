"""The SeFlow++ loss (himo_lib.models.loss): each term on tiny hand-computed clouds, the 256-point
guard, the cluster target and its constant fallback, NaN skipping, and the KD-tree vs brute-force
nearest-neighbour paths (same loss, same gradients)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from himo_lib.errors import ConfigError, InputError  # noqa: E402
from himo_lib.models.loss import (DYNAMIC_MIN_POINTS, TERMS, LossSample, SeFlowPPLoss,  # noqa: E402
                                  nearest_index, seflowpp_sample_loss, truncated_chamfer)


def val(x) -> float:
    return float(x.detach())


def t(x, dtype=torch.float32):
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def grid(n: int, spacing: float = 10.0) -> np.ndarray:
    """n points on a line-free 3-D grid, ``spacing`` apart (nearest neighbours are unambiguous)."""
    k = int(math.ceil(n ** (1 / 3)))
    ijk = np.stack(np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 3)
    return (ijk[:n] * spacing).astype(np.float32)


# ------------------------------------------------------------------ chamfer and static (tiny)
def test_chamfer_and_static_by_hand():
    pc0 = t([[0, 0, 0], [1, 0, 0]])
    flow = t([[0.5, 0, 0], [0, 0, 0]]).requires_grad_(True)
    # fwd = (0.5,0,0), (1,0,0); pc1 has a point 2 m away (d² = 4, kept) and one 9 m away (cut)
    pc1 = t([[0.5, 0, 0], [3, 0, 0], [10, 0, 0]])
    # bwd = (-0.5,0,0), (1,0,0) and pch1 matches it exactly
    pch1 = t([[-0.5, 0, 0], [1, 0, 0]])
    lab = np.zeros(2, np.int64)
    out = seflowpp_sample_loss(pc0, pc1, pch1, flow, lab, np.zeros(3, np.int64), lab)
    # CD(fwd, pc1): mean(0, 0.25) + mean(0, 4) [81 cut] = 0.125 + 2 = 2.125; CD(bwd, pch1) = 0
    assert val(out["chamfer_dis"]) == pytest.approx(0.5 * 2.125)
    # ‖f‖ over the static points: mean(0.5, 0) = 0.25
    assert val(out["static_flow_loss"]) == pytest.approx(0.25)
    assert val(out["dynamic_chamfer_dis"]) == 0.0
    assert val(out["cluster_based_pc0pc1"]) == 0.0
    # gradient of the static term: f/‖f‖/2 on the first row, 0 (not NaN) on the zero row
    flow.grad = None
    out["static_flow_loss"].backward()
    assert torch.allclose(flow.grad, t([[0.5, 0, 0], [0, 0, 0]]))


def test_truncated_chamfer_nan_when_all_cut_and_skipped_in_batch():
    pc0 = t([[0, 0, 0]])
    far = t([[5, 0, 0]])  # d² = 25 > 4 both ways
    assert math.isnan(float(truncated_chamfer(pc0, far)))
    assert math.isnan(float(truncated_chamfer(pc0, far[:0])))
    flow = torch.zeros(1, 3, requires_grad=True)
    s = LossSample(pc0, far, far, t([0], torch.int64), t([0], torch.int64), t([0], torch.int64))
    total, values = SeFlowPPLoss()([s], [flow])
    assert math.isnan(values["chamfer_dis"])
    assert values["static_flow_loss"] == 0.0
    assert torch.isfinite(total)
    total.backward()  # the graph exists even when every term is skipped or 0
    assert flow.grad is not None and torch.isfinite(flow.grad).all()
    # a second, finite sample: the mean is over the samples where the term is finite
    near = t([[0.5, 0, 0]])
    s2 = LossSample(pc0, near, near, s.label0, s.label1, s.labelh)
    _, values = SeFlowPPLoss()([s, s2], [flow, torch.zeros(1, 3)])
    assert values["chamfer_dis"] == pytest.approx(0.5 * (0.5 + 0.5))


# ------------------------------------------------------------------ dynamic chamfer + guard
def _dyn_case(n0: int, n1: int, nh: int):
    base = grid(n0)
    pc0 = t(base)
    pc1 = t(base + np.float32([1, 0, 0]))  # d² = 1 both ways
    pch1 = t(base - np.float32([0.5, 0, 0]))  # d² = 0.25 both ways
    l0 = np.full(n0, 2, np.int64)
    l1 = np.zeros(n0, np.int64)
    l1[:n1] = 3
    lh = np.zeros(n0, np.int64)
    lh[:nh] = 1
    return pc0, pc1, pch1, l0, l1, lh


def test_dynamic_chamfer_by_hand_and_guard():
    n = DYNAMIC_MIN_POINTS + 44
    pc0, pc1, pch1, l0, l1, lh = _dyn_case(n, n, n)
    flow = torch.zeros(n, 3)
    out = seflowpp_sample_loss(pc0, pc1, pch1, flow, l0, l1, lh)
    assert val(out["dynamic_chamfer_dis"]) == pytest.approx(0.5 * (2.0 + 0.5))
    # pch1 with exactly 256 dynamic points: only the forward part (the ½ stays)
    pc0, pc1, pch1, l0, l1, lh = _dyn_case(n, n, DYNAMIC_MIN_POINTS)
    out = seflowpp_sample_loss(pc0, pc1, pch1, flow, l0, l1, lh)
    assert val(out["dynamic_chamfer_dis"]) == pytest.approx(0.5 * 2.0)
    # pc1 with exactly 256 dynamic points: no dynamic term, no cluster term
    pc0, pc1, pch1, l0, l1, lh = _dyn_case(n, DYNAMIC_MIN_POINTS, n)
    out = seflowpp_sample_loss(pc0, pc1, pch1, flow, l0, l1, lh)
    assert val(out["dynamic_chamfer_dis"]) == 0.0
    assert val(out["cluster_based_pc0pc1"]) == 0.0
    # and pc0 with 256: the same
    pc0, pc1, pch1, l0, l1, lh = _dyn_case(n, n, n)
    l0[DYNAMIC_MIN_POINTS:] = 0
    out = seflowpp_sample_loss(pc0, pc1, pch1, flow, l0, l1, lh)
    assert val(out["dynamic_chamfer_dis"]) == 0.0


# ------------------------------------------------------------------ cluster term
def test_cluster_target_by_hand():
    n = 300
    base = grid(n)
    l0 = np.where(np.arange(n) < 150, 2, 3).astype(np.int64)
    shift = np.where(l0[:, None] == 2, np.float32([1, 0, 0]), np.float32([0, 2, 0])).astype(np.float32)
    shift[0] = [1.5, 0, 0]  # the farthest raw NN of cluster 2, but its neighbour is static …
    shift[7] = [1.2, 0, 0]  # … so the next farthest gives the target (1.2, 0, 0)
    pc1 = base + shift
    l1 = np.full(n, 4, np.int64)
    l1[0] = 0
    flow = torch.zeros(n, 3, requires_grad=True)
    out = seflowpp_sample_loss(t(base), t(pc1), t(base), flow, l0, l1, l0)
    # ‖0 − t‖: 1.2 on cluster 2's 150 points, 2 on cluster 3's 150
    assert val(out["cluster_based_pc0pc1"]) == pytest.approx((150 * 1.2 + 150 * 2.0) / 300, rel=1e-6)
    out["cluster_based_pc0pc1"].backward()
    g = flow.grad.numpy()
    np.testing.assert_allclose(g[1], [-1 / 300, 0, 0], rtol=1e-5)  # d‖f − t‖/df = (f − t)/‖f − t‖ / 300
    np.testing.assert_allclose(g[200], [0, -1 / 300, 0], rtol=1e-5)
    # label 1 is dynamic but no cluster: no cluster target, no static loss
    l0b = l0.copy()
    l0b[150:] = 1
    out = seflowpp_sample_loss(t(base), t(pc1), t(base), torch.zeros(n, 3), l0b, l1, l0b)
    assert val(out["cluster_based_pc0pc1"]) == pytest.approx(1.2, rel=1e-6)
    assert val(out["static_flow_loss"]) == 0.0


def test_cluster_fallback_is_constant():
    n = 300
    base = grid(n)
    l0 = np.full(n, 2, np.int64)
    # each pc0 point's neighbour is its static copy 1 m away; the dynamic points of pc1 are far up
    copies = base + np.float32([1, 0, 0])
    far = base + np.float32([0, 0, 1000])
    pc1 = np.concatenate([copies, far])
    l1 = np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)]
    flow = torch.zeros(n, 3, requires_grad=True)
    out = seflowpp_sample_loss(t(base), t(pc1), t(base), flow, l0, l1, l0)
    # raw CD: mean of pc0→pc1 (all 1) + mean of pc1→pc0 entries ≤ 4 (the copies, 1; far ones cut)
    assert val(out["cluster_based_pc0pc1"]) == pytest.approx(2.0)
    assert not out["cluster_based_pc0pc1"].requires_grad


# ------------------------------------------------------------------ NN paths
def _random_sample(rng, n0=400, n1=380, nh=390):
    pc0 = rng.uniform(-20, 20, (n0, 3)).astype(np.float32)
    pc1 = (pc0[:n1] + rng.normal(0, 0.3, (n1, 3))).astype(np.float32)
    pch1 = (pc0[:nh] - rng.normal(0, 0.3, (nh, 3))).astype(np.float32)
    lab = lambda n: np.where(rng.random(n) < 0.8, rng.integers(2, 6, n), 0).astype(np.int64)  # noqa: E731
    return t(pc0), t(pc1), t(pch1), lab(n0), lab(n1), lab(nh)


def test_kdtree_and_brute_force_agree():
    rng = np.random.default_rng(3)
    pc0, pc1, pch1, l0, l1, lh = _random_sample(rng)
    np.testing.assert_array_equal(nearest_index(pc0, pc1, method="kdtree").numpy(),
                                  nearest_index(pc0, pc1, method="brute").numpy())
    f0 = torch.as_tensor(rng.normal(0, 0.2, (pc0.shape[0], 3)), dtype=torch.float32)
    res = {}
    for m in ("kdtree", "brute"):
        flow = f0.clone().requires_grad_(True)
        s = LossSample(pc0, pc1, pch1, t(l0, torch.int64), t(l1, torch.int64), t(lh, torch.int64))
        total, values = SeFlowPPLoss(method=m)([s], [flow])
        total.backward()
        res[m] = (float(total.detach()), values, flow.grad.clone())
    assert res["kdtree"][1]["dynamic_chamfer_dis"] > 0 and res["kdtree"][1]["cluster_based_pc0pc1"] > 0
    assert res["kdtree"][0] == pytest.approx(res["brute"][0], rel=1e-6)
    for k in TERMS:
        assert res["kdtree"][1][k] == pytest.approx(res["brute"][1][k], rel=1e-6)
    torch.testing.assert_close(res["kdtree"][2], res["brute"][2], rtol=1e-5, atol=1e-7)


def test_bounded_search_marks_far_points():
    rng = np.random.default_rng(4)
    a = t(rng.uniform(-20, 20, (300, 3)))
    b = t(rng.uniform(-20, 20, (250, 3)))
    true = torch.cdist(a.double(), b.double()).min(dim=1).values.numpy()
    assert (true > 2.0).any() and (true < 2.0).any()
    for m in ("kdtree", "brute"):
        idx = nearest_index(a, b, method=m, max_dist=2.0).numpy()
        np.testing.assert_array_equal(idx < 0, true >= 2.0)
        np.testing.assert_array_equal(idx[idx >= 0], nearest_index(a, b, method=m).numpy()[idx >= 0])


def test_chamfer_gradient_is_the_analytic_one():
    rng = np.random.default_rng(5)
    a = torch.as_tensor(rng.uniform(-1, 1, (30, 3)), dtype=torch.float64).requires_grad_(True)
    b = torch.as_tensor(rng.uniform(-1, 1, (25, 3)), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: truncated_chamfer(x, b), (a,), eps=1e-7, atol=1e-6)


# ------------------------------------------------------------------ bad input
def test_bad_input_is_named():
    pc0 = torch.zeros(3, 3)
    with pytest.raises(InputError, match="flow"):
        seflowpp_sample_loss(pc0, pc0, pc0, torch.zeros(2, 3), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="label1"):
        seflowpp_sample_loss(pc0, pc0, pc0, torch.zeros(3, 3), np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ConfigError, match="unknown loss term"):
        SeFlowPPLoss(weights={"chamfer": 1.0})
    with pytest.raises(ConfigError, match="method"):
        SeFlowPPLoss(method="faiss")


# ------------------------------------------------------------------ the loss finds the motion
def test_free_flow_fitted_to_the_loss_recovers_the_gt_motion():
    """Adam on a free per-point flow, minimising the SeFlow++ loss of a simulated window with
    perfect labels (GT movers: instance + 1), moves the dynamic points most of the way to their GT
    residual flow and keeps the static ones near zero: the terms, frames and labels fit together."""
    from himo_lib.estimators.base import window
    from himo_lib.models.inputs import network_inputs
    from himo_lib.motion import next_T_cur, residual_from_full_flow
    from himo_lib.sim import simulate

    scene = simulate("av2", frames=3, seed=0, column_scale=0.1)

    def labels(i):
        f = scene.frames[i]
        r = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, i))
        moving = np.linalg.norm(r, axis=1) > 0.05
        return np.where(moving & (f.gt.instance_id > 0), f.gt.instance_id + 1, 0).astype(np.int64), r

    ni = network_inputs(window(scene, 1), None)
    (l0, r0), (l1, _), (lh, _) = labels(1), labels(2), labels(0)
    gt = r0[ni.index0] @ np.asarray(window(scene, 1).next_T_cur)[:3, :3].T  # in the network frame
    dyn = l0[ni.index0] > 0
    assert dyn.sum() > DYNAMIC_MIN_POINTS
    s = LossSample(t(ni.pc0), t(ni.pc1), t(ni.pch1), l0[ni.index0], l1[ni.index1], lh[ni.indexh])
    flow = torch.zeros(ni.pc0.shape[0], 3, requires_grad=True)
    opt = torch.optim.Adam([flow], lr=0.1)
    loss = SeFlowPPLoss()
    first = None
    for _ in range(30):
        total, _ = loss([s], [flow])
        first = first if first is not None else float(total.detach())
        opt.zero_grad()
        total.backward()
        opt.step()
    err = np.linalg.norm(flow.detach().numpy() - gt, axis=1)
    zero = np.linalg.norm(gt, axis=1)
    assert float(total.detach()) < 0.5 * first
    assert err[dyn].mean() < 0.5 * zero[dyn].mean()  # measured: 2.88 m -> 0.43 m (static 0.07 m)
    assert err[~dyn].mean() < 0.2
