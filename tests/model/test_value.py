import math

import pytest
import torch

from navintent_torch.model.dynamics import default_controls, step
from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build
from navintent_torch.model.value import QFunction, discounted_cost, from_goal_frame, to_goal_frame
from navintent_torch.testing import assert_close


@pytest.fixture(scope="module")
def q():
    return QFunction(load_or_build(SMALL_SETTINGS, progress=False).double())


def test_goal_frame_closed_form():
    z = torch.tensor([2.0, 3.0, 1.0, 0.5], dtype=torch.float64)
    g = torch.tensor([1.0, 1.0, math.pi / 2], dtype=torch.float64)
    # relative position (1, 2) rotated by -pi/2 -> (2, -1); heading 1 - pi/2
    assert_close(
        to_goal_frame(z, g), torch.tensor([2.0, -1.0, 1.0 - math.pi / 2, 0.5], dtype=torch.float64), atol=1e-12
    )


def test_goal_frame_sign_matches_ttr_invariance(q):
    """Rotating by -theta_g (not +theta_g): a person 3 m behind a goal, walking at it, needs the
    straight run, so the world-frame value is the ray's TTR (2.52 s, as for the goal-frame state
    (-3, 0, 0, 1)); rotating by +theta_g would give the goal-frame state (3, 0, pi, 1), past the goal,
    which is more than a second longer."""
    from navintent_torch.model.ttr_reference import ray_ttr

    g = torch.tensor([[5.0, 5.0, math.pi / 2]], dtype=torch.float64)
    z = torch.tensor([[5.0, 2.0, math.pi / 2, 1.0]], dtype=torch.float64)  # below the goal, walking +y
    local = to_goal_frame(z, g)
    assert_close(local, torch.tensor([[-3.0, 0.0, 0.0, 1.0]], dtype=torch.float64), atol=1e-12)
    # the TTR through the value function, in the world frame, is that of the straight run
    straight = float(q.table(local))
    assert abs(straight - float(ray_ttr(torch.tensor(3.0), torch.tensor(1.0)))) < 0.3
    wrong = torch.tensor([[3.0, 0.0, math.pi, 1.0]], dtype=torch.float64)  # the +theta_g frame
    assert float(q.table(wrong)) > straight + 0.8
    # Q in the world frame is the discounted TTR of the goal-frame successors, and the best control
    # keeps walking straight at the goal (omega = 0)
    qv = q(z, g, 0.99)[0]
    nxt = step(local[:, None], default_controls(torch.float64), 0.2)
    assert_close(qv, discounted_cost(q.table(nxt), 0.99, 0.2)[0], atol=1e-9)
    assert float(default_controls(torch.float64)[qv.argmax(), 0]) == 0.0


def test_discounted_cost_closed_forms():
    ttr = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    h = 0.2
    for gamma in (0.5, 0.9, 0.99):
        # the explicit discounted sum of -h over the K + 1 steps until arrival
        expect = torch.tensor(
            [-h * sum(gamma**i for i in range(round(t / h) + 1)) for t in ttr.tolist()], dtype=torch.float64
        )
        assert_close(discounted_cost(ttr, gamma, h), expect, atol=1e-12)
    assert_close(discounted_cost(ttr, 1.0, h), -h * (ttr / h + 1), atol=1e-12)
    assert_close(discounted_cost(ttr, 1 - 1e-9, h), -h * (ttr / h + 1), atol=1e-6)
    with pytest.raises(ValueError):
        discounted_cost(ttr, 1.5, h)


def test_q_is_discounted_ttr_of_the_next_state(q):
    z = torch.tensor([[1.0, -2.0, 0.3, 1.0]], dtype=torch.float64)
    g = torch.tensor([[4.0, 1.0, 0.5]], dtype=torch.float64)
    nxt = step(z[:, None], default_controls(torch.float64), 0.2)
    ttr = q.table(to_goal_frame(nxt, g[:, None]))
    assert_close(q(z, g, 0.9), discounted_cost(ttr, 0.9, 0.2), atol=1e-12)
    assert q(z, g, 0.9).shape == (1, 35)
    assert (q(z, g, 0.9) < 0).all()


def test_rigid_motion_invariance(q):
    gen = torch.Generator().manual_seed(3)
    z = torch.cat(
        [
            torch.rand(20, 2, generator=gen) * 6 - 3,
            torch.rand(20, 1, generator=gen) * 6 - 3,
            torch.rand(20, 1, generator=gen) * 2,
        ],
        -1,
    ).double()
    g = torch.cat([torch.rand(20, 2, generator=gen) * 6 - 3, torch.rand(20, 1, generator=gen) * 6 - 3], -1).double()
    base = q(z, g, 0.95)
    for ang, shift in ((0.7, (1.0, -2.0)), (-2.5, (3.0, 0.5)), (math.pi, (0.0, 0.0))):
        c, s = math.cos(ang), math.sin(ang)
        R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        t = torch.tensor(shift, dtype=torch.float64)
        z2 = z.clone()
        g2 = g.clone()
        z2[:, :2] = z[:, :2] @ R.T + t
        g2[:, :2] = g[:, :2] @ R.T + t
        z2[:, 2] = z[:, 2] + ang
        g2[:, 2] = g[:, 2] + ang
        assert_close(q(z2, g2, 0.95), base, atol=1e-8)


def test_broadcast_over_goals_and_gammas(q):
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [1.0, 1.0, 1.0, 0.5]], dtype=torch.float64)
    goals = torch.tensor([[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0], [0.0, 3.0, 1.0]], dtype=torch.float64)
    gam = torch.tensor([0.9, 0.99], dtype=torch.float64)
    out = q(z[:, None, None], goals[None, :, None], gam[None, None, :])
    assert out.shape == (2, 3, 2, 35)
    assert_close(out[1, 2, 0], q(z[1], goals[2], 0.9), atol=1e-12)
    # heading toward the goal is better than away at full speed
    assert q(z[:1], goals[:1], 0.99).max() > q(z[:1], goals[1:2], 0.99).max()


def test_bad_input(q):
    with pytest.raises(ValueError, match="goals"):
        q(torch.zeros(1, 4, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64), 0.9)
    with pytest.raises(ValueError, match="NaN"):
        q(torch.full((1, 4), float("nan"), dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), 0.9)


def test_from_goal_frame_inverts_to_goal_frame():
    gen = torch.Generator().manual_seed(8)
    z = torch.cat(
        [
            torch.randn(30, 2, generator=gen, dtype=torch.float64) * 5,
            (torch.rand(30, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi,
            torch.rand(30, 1, generator=gen, dtype=torch.float64) * 2,
        ],
        -1,
    )
    g = torch.cat(
        [
            torch.randn(30, 2, generator=gen, dtype=torch.float64) * 5,
            torch.randn(30, 1, generator=gen, dtype=torch.float64) * 4,
        ],
        -1,
    )
    back = from_goal_frame(to_goal_frame(z, g), g)
    assert_close(back[:, [0, 1, 3]], z[:, [0, 1, 3]], atol=1e-12)
    assert_close(torch.sin(back[:, 2] - z[:, 2]), torch.zeros(30, dtype=torch.float64), atol=1e-12)
    assert ((back[:, 2] >= -math.pi) & (back[:, 2] < math.pi)).all()


@pytest.mark.parametrize("product", [True, False])
def test_ttr_next_local_equals_world_frame(q, product):
    """Goal-frame states give the TTR of the world-frame state and goal; for a product control set
    (looked up per turn rate and per acceleration) and for a permuted, non-product order alike."""
    gen = torch.Generator().manual_seed(9)
    qq = q if product else QFunction(q.table, default_controls(torch.float64).flip(0))
    assert qq._product == product
    z = torch.cat(
        [
            torch.randn(12, 1, 2, generator=gen, dtype=torch.float64) * 4,
            torch.randn(12, 1, 1, generator=gen, dtype=torch.float64) * 3,
            torch.rand(12, 1, 1, generator=gen, dtype=torch.float64) * 2.2,
        ],
        -1,
    )
    g = torch.cat(
        [
            torch.randn(12, 5, 2, generator=gen, dtype=torch.float64) * 4,
            torch.randn(12, 5, 1, generator=gen, dtype=torch.float64) * 3,
        ],
        -1,
    )
    world = qq.ttr_next(z, g)
    assert_close(qq.ttr_next_local(to_goal_frame(z, g)), world, atol=1e-9)
    # and both equal the table at the goal-frame successors, control by control
    nxt = step(z[..., None, :], qq.controls, qq.h)
    assert_close(world, qq.table(to_goal_frame(nxt, g[..., None, :])), atol=1e-9)
