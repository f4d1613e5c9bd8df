"""The fusion center's setpoints: leaders fly the plan, followers Σ α_ij x̂_j, all at the wire's
float32, and each vehicle gets its own estimate back."""

import numpy as np

from gcs.fusion import FusionCenter
from gcs.planning.plan import make_plan
from gcs.scenario import load_scenario


def test_setpoints_follow_the_paper_law_at_wire_precision() -> None:
    sc = load_scenario(None)
    traj = make_plan(sc, 60.0).trajectory
    fc = FusionCenter(sc, traj, 200)
    rng = np.random.default_rng(8)
    y = rng.normal(0.0, 1.0, (3, len(sc.measured_orders), sc.graph.n_rows))
    for k in range(120):
        out = fc.step(k, y, None)
    x, lead = out.estimate, fc.lead_all[119]
    alpha = np.asarray(sc.formation.alpha)
    f32 = np.float32
    assert out.ref.dtype == np.float64 and np.array_equal(out.ref, out.ref.astype(f32))
    assert np.array_equal(out.ref[:3], lead.transpose(2, 1, 0).astype(f32))
    want = np.einsum("fl,aol->foa", alpha, x[:, :, :3])
    np.testing.assert_allclose(out.ref[3:, :4], want, rtol=1e-7, atol=1e-7)
    snap = np.einsum("fl,al->fa", alpha, lead[:, 4, :])
    np.testing.assert_allclose(out.ref[3:, 4], snap, rtol=1e-7, atol=1e-9)
    assert np.array_equal(out.fb_pos_m, x[:, 0, :].T.astype(f32))
    assert np.array_equal(out.fb_vel_m_s, x[:, 1, :].T.astype(f32))
    assert out.fb_pos_m.flags.c_contiguous and out.fb_vel_m_s.flags.c_contiguous
