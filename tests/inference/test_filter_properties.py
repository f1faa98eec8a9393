"""Property-based checks (hypothesis) of the filter's and the Kalman front end's inputs: random
shapes, dtypes, NaN and inf, masks and controls get ``ValueError`` or ``TypeError`` (the
documented exceptions) or a result, never another exception or a silent NaN."""

from __future__ import annotations

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from navintent_torch.data.smoothing import KalmanState, kalman_gate_step, kalman_rts_smooth  # noqa: E402
from navintent_torch.inference.filter import FilterConfig, IntentFilter, run_filter  # noqa: E402

SETTINGS = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
CFG = FilterConfig(n_goals=4)
DOCUMENTED = (ValueError, TypeError)

values = st.one_of(st.floats(-20, 20), st.sampled_from([float("nan"), float("inf"), -float("inf"), 0.0, 1e30]))
dtypes = st.sampled_from([torch.float32, torch.float64, torch.int64, torch.bool])


@st.composite
def tensors(draw, max_dims=4):
    shape = tuple(draw(st.lists(st.integers(0, 4), min_size=0, max_size=max_dims)))
    n = 1
    for s in shape:
        n *= s
    vals = draw(st.lists(values, min_size=n, max_size=n))
    dt = draw(dtypes)
    t = torch.tensor(vals, dtype=torch.float64).reshape(shape)
    if dt in (torch.int64, torch.bool):
        t = torch.nan_to_num(t, nan=0.0, posinf=1.0, neginf=-1.0).clamp(-5, 40)
    return t.to(dt)


@st.composite
def tracks(draw):
    """Mostly well-shaped (B, T, 4) states and (B, T-1, 2) controls, with bad values or a bad shape now and then."""
    B, T = draw(st.integers(0, 3)), draw(st.integers(1, 5))
    states = torch.tensor(
        draw(st.lists(st.floats(-5, 5), min_size=B * T * 4, max_size=B * T * 4)), dtype=torch.float64
    ).reshape(B, T, 4)
    states[..., 3] = states[..., 3].abs() / 3
    controls = torch.tensor(
        draw(st.lists(st.floats(-1.5, 1.5), min_size=B * (T - 1) * 2, max_size=B * (T - 1) * 2)), dtype=torch.float64
    ).reshape(B, T - 1, 2)
    kind = draw(st.sampled_from(["ok", "nan_state", "nan_control", "big_control", "shape", "random", "indices"]))
    if kind == "nan_state" and states.numel():
        states.view(-1)[draw(st.integers(0, states.numel() - 1))] = float("nan")
    elif kind == "nan_control" and controls.numel():
        controls.view(-1)[0] = float("inf")
    elif kind == "big_control" and controls.numel():
        controls.view(-1)[0] = 7.0
    elif kind == "shape":
        controls = controls[:, :-1] if controls.shape[1] else torch.zeros(B, 3, 2)
    elif kind == "random":
        states, controls = draw(tensors()), draw(tensors())
    elif kind == "indices":
        controls = torch.randint(-2, 40, (B, T - 1))
    mask = draw(st.sampled_from([None, "lengths", "bool", "bad"]))
    if mask == "lengths":
        mask = torch.randint(0, T + 2, (B,))
    elif mask == "bool":
        mask = torch.rand(B, T) > 0.3
    elif mask == "bad":
        mask = torch.ones(B + 1, T, dtype=torch.bool)
    return states, controls, mask


@SETTINGS
@given(data=tracks(), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_run_filter_gives_documented_errors_or_finite_beliefs(small_policy, data, dtype):
    states, controls, mask = data
    if states.is_floating_point():
        states = states.to(dtype)
    if controls.is_floating_point():
        controls = controls.to(dtype)
    try:
        run = run_filter(small_policy, states, controls, mask, config=CFG, generator=0)
    except DOCUMENTED:
        return
    assert torch.isfinite(run.beta).all() and not torch.isnan(run.belief.log_w).any()


@SETTINGS
@given(states=tensors(3), controls=tensors(3), mask=st.one_of(st.none(), tensors(2)))
def test_filter_update_and_init_give_documented_errors(small_policy, states, controls, mask):
    flt = IntentFilter(small_policy, CFG)
    try:
        b = flt.init(states, generator=0)
    except DOCUMENTED:
        b = flt.init(torch.zeros(2, 4), generator=0)
    try:
        out = flt.update(b, states, controls, mask=mask, generator=0)
    except DOCUMENTED:
        return
    assert not torch.isnan(out.log_w).any()


@SETTINGS
@given(
    times=tensors(2),
    positions=tensors(3),
    mask=st.one_of(st.none(), tensors(2)),
    causal=st.booleans(),
    gate=st.sampled_from([None, 0.9999, 0.5]),
)
def test_the_kalman_front_end_gives_documented_errors(times, positions, mask, causal, gate):
    try:
        pos, vel, acc = kalman_rts_smooth(times, positions, mask, causal=causal, gate_quantile=gate)
    except DOCUMENTED:
        return
    assert torch.isfinite(pos).all() and torch.isfinite(vel).all()


@SETTINGS
@given(z=tensors(2), observed=st.one_of(st.none(), tensors(1)), dt=st.one_of(values, tensors(1)), rej=st.integers(0, 5))
def test_the_gate_step_gives_documented_errors(z, observed, dt, rej):
    st0 = KalmanState.start(torch.zeros(2, 2, dtype=torch.float64))
    try:
        new, step = kalman_gate_step(st0, z, observed, dt, max_rejections=max(1, rej))
    except DOCUMENTED:
        return
    assert torch.isfinite(new.x).all() and step.accepted.dtype == torch.bool
