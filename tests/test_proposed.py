"""The proposed controller (Fig. 1, 2; SPEC §5): τ = FFNN(x1) + M̂(q) u_FN(x2) (+ ĥ). Gradients reach
every learnable parameter through a closed-loop rollout; with an exact nominal model the decoupling
of eq. 2 makes joint 1 blind to joint 2's motion (coupling index), unlike model-referenced gain
scheduling; servo mode adds the commands; argument errors; TunablePID and the generic
serialization checks."""

from __future__ import annotations

import io
import math

import pytest
import torch
from torch import nn

from fnn_torch import dynamics, load_robot, make_plant, simulate
from fnn_torch.control.controllers import PID, ModelReferencedGS, TunablePID
from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.proposed import FNNController
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.run.serialization import controller_from_dict, controller_to_dict
from fnn_torch.sim.reference import concat_batch, sine, time_grid

F64 = torch.float64
A = math.radians(1.0)  # paper: 1° sine at 1 rad/s
KP, KV, KI = 100.0, 20.0, 25.0  # per rule: q̈ = u_FN ⇒ ω_n = 10 rad/s, ζ ≈ 1 near zero error


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def one_link():
    return load_robot("one_link")


def zero_ffnn(dof: int) -> FFNN:
    net = FFNN(dof, seed=0)
    with torch.no_grad():
        net.w1.zero_()
        net.w2.zero_()
    return net


# -- the control law --------------------------------------------------------------------------------
def test_torque_law_is_ffnn_plus_decoupled_fngs(two_link):
    g = torch.Generator().manual_seed(0)
    B = 3
    q, qd = 0.5 * torch.randn(B, 2, generator=g, dtype=F64), torch.randn(B, 2, generator=g, dtype=F64)
    ref = tuple(x + 0.01 * torch.randn(B, 2, generator=g, dtype=F64) for x in (q, qd, torch.zeros(B, 2, dtype=F64)))
    ff, fb = FFNN(2, seed=1), FNGS(2, kp=KP, ki=KI, kv=KV, dt=2e-3)
    M = dynamics.mass_matrix(two_link, q)
    h = dynamics.bias_torques(two_link, q, qd)
    with torch.no_grad():
        u_ff = ff(*ref)
        for nominal, bias in ((two_link, True), (two_link, False), (None, False)):
            ctrl = FNNController(ff, fb, nominal=nominal, nominal_bias=bias)
            state = ctrl.init_state((B,))
            u, new_state, info = ctrl(state, ref, (q, qd))
            u_fb = info["u_fb"]
            torch.testing.assert_close(info["u_ff"], u_ff)
            if nominal is None:
                expected = u_ff + u_fb  # α̂ = I
            else:
                expected = u_ff + (M @ u_fb.unsqueeze(-1)).squeeze(-1) + (h if bias else 0.0)
            torch.testing.assert_close(u, expected, rtol=1e-12, atol=1e-12)
            u_ref, _, _ = fb.compensate(fb.init_state((B,)), ref[0] - q, ref[1] - qd)
            torch.testing.assert_close(u_fb, u_ref)
            assert torch.equal(new_state["integral"], (ref[0] - q) * fb.dt)
        no_ff, _, info = FNNController(None, fb, nominal=two_link)(state, ref, (q, qd))
        assert "u_ff" not in info
        torch.testing.assert_close(no_ff, (M @ info["u_fb"].unsqueeze(-1)).squeeze(-1), rtol=1e-12, atol=1e-12)


# -- gradients through a closed loop ----------------------------------------------------------------
@pytest.mark.parametrize("feedforward, feedback", [("linear", "fngs"), ("tanh", "fngs"), ("linear", "pid")])
def test_gradients_reach_every_parameter_through_rollout(two_link, feedforward, feedback):
    plant = make_plant(two_link, friction=())
    ref = sine(time_grid(0.03, 2e-3), dof=2, phase=(0.0, math.pi / 2))  # case 2, 16 control steps
    ff = FFNN(2, activation=feedforward, seed=3, output_scale=0.5)
    fb = (FNGS(2, kp=KP, ki=KI, kv=KV, dt=2e-3) if feedback == "fngs"
          else TunablePID([KP, KP], [KI, KI], [KV, KV], dt=2e-3))
    ctrl = FNNController(ff, fb, nominal=two_link, nominal_bias=True)
    q0 = ref.q[0] + torch.tensor([[0.006, -0.004]], dtype=F64)  # start off the reference: errors of a few scale units
    qd0 = ref.qd[0] + torch.tensor([[0.05, -0.08]], dtype=F64)
    traj = simulate(plant, ctrl, ref, dt=1e-3, q0=q0, qd0=qd0)
    loss = (traj.error ** 2).sum() + 1e-3 * (traj.u ** 2).sum()
    loss.backward()
    names = {n for n, _ in ctrl.named_parameters()}
    expected = {"feedforward.w1", "feedforward.w2"}
    expected |= {"feedforward.b1", "feedforward.b2"} if feedforward == "tanh" else set()
    expected |= {"feedback.centers", "feedback.width_weight"} if feedback == "fngs" else set()
    expected |= {"feedback.gain_weight"}
    assert names == expected
    for name, p in ctrl.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        if name == "feedback.gain_weight" and feedback == "fngs":
            mask = fb.masks.expand_as(p).bool()  # Table 1: masked terms never act, so get no gradient
            assert torch.all(p.grad[mask] != 0), name
            assert torch.all(p.grad[~mask] == 0), name
        else:
            assert torch.all(p.grad != 0), (name, p.grad)


# -- decoupling ---------------------------------------------------------------------------------------
def coupling_references(horizon: float = 1.5, dt: float = 2e-3):
    """Batch of 4 references on two_link: [0] joint 1 at rest, joint 2 the case-2 sine (cos); [1] both at
    rest; [2] case 2 (both 1° 1 rad/s sines, joint 2 +90°); [3] case 2 with joint 2 at rest."""
    t = time_grid(horizon, dt)
    return concat_batch([sine(t, dof=2, amplitude=(0.0, A), phase=(0.0, math.pi / 2)),
                         sine(t, dof=2, amplitude=(0.0, 0.0)),
                         sine(t, dof=2, phase=(0.0, math.pi / 2)),
                         sine(t, dof=2, amplitude=(A, 0.0))])


def coupling_indices(traj) -> tuple[float, float, float]:
    """Coupling index: peak error of joint 1 caused by joint 2's motion, over joint 2's amplitude A.

    static: joint 1's reference constant, joint 2 moving (run 0); the same with joint 2 at rest (run 1)
    is the baseline, which must stay at zero. case2: both move (run 2) against joint 2 at rest (run 3),
    the difference of joint 1's error traces. Returns (static, baseline, case2)."""
    e1 = traj.error[..., 0]
    return (float(e1[:, 0].abs().max()) / A, float(e1[:, 1].abs().max()) / A,
            float((e1[:, 2] - e1[:, 3]).abs().max()) / A)


@pytest.fixture(scope="module")
def coupling_runs(two_link):
    plant = make_plant(two_link, friction=())
    refs = coupling_references()
    runs = {}
    with torch.no_grad():
        ctrl = FNNController(zero_ffnn(2), FNGS(2, kp=KP, ki=KI, kv=KV, dt=2e-3), nominal=two_link, nominal_bias=True)
        runs["proposed"] = simulate(plant, ctrl, refs, dt=2e-3)
        runs["mrgs"] = simulate(plant, ModelReferencedGS(two_link, kp=KP, ki=KI, kv=KV, dt=2e-3), refs, dt=2e-3)
    return runs


def test_proposed_controller_decouples_the_joints(coupling_runs):
    traj = coupling_runs["proposed"]
    static, baseline, case2 = coupling_indices(traj)
    print(f"proposed: coupling index static {static:.3e}, baseline {baseline:.1e}, case 2 {case2:.3e}")
    assert baseline < 1e-10  # at rest with exact gravity compensation nothing moves
    assert static < 1e-3 and case2 < 1e-3
    # joint 2 does follow its sine (the coupling index is not small because nothing moved)
    assert float(traj.q[:, 0, 1].max() - traj.q[:, 0, 1].min()) > 0.9 * A  # cos from 0 to 1.5 rad
    assert float(traj.error[:, 2].abs().max()) < 0.05 * A


def test_zero_weight_ffnn_is_no_ffnn(two_link, coupling_runs):
    plant = make_plant(two_link, friction=())
    refs = coupling_references(horizon=0.06)
    with torch.no_grad():
        ctrl = FNNController(None, FNGS(2, kp=KP, ki=KI, kv=KV, dt=2e-3), nominal=two_link, nominal_bias=True)
        traj = simulate(plant, ctrl, refs, dt=2e-3)
    torch.testing.assert_close(traj.q, coupling_runs["proposed"].q[:traj.q.shape[0]], rtol=0, atol=1e-15)


def test_model_referenced_gs_does_not_decouple(coupling_runs):
    static, baseline, case2 = coupling_indices(coupling_runs["mrgs"])
    p_static, _, p_case2 = coupling_indices(coupling_runs["proposed"])
    print(f"model-referenced GS: coupling index static {static:.3e}, baseline {baseline:.1e}, case 2 {case2:.3e}; "
          f"ratio to proposed {static / p_static:.0f}x, {case2 / p_case2:.0f}x")
    assert baseline < 1e-10
    assert static > 1e-3 and case2 > 1e-3
    assert static > 100 * p_static and case2 > 100 * p_case2


# -- servo mode ---------------------------------------------------------------------------------------
def test_servo_mode_adds_feedforward_and_feedback(one_link):
    plant = make_plant(one_link, mode="servo")
    ref = sine(time_grid(0.4, 2e-3), amplitude=0.2, omega=5.0)
    kp, kv = (float(g[0]) for g in ServoLoop().equivalent_gains(one_link.actuators.motor_constant))
    ff = FFNN(1, seed=0)
    with torch.no_grad():  # the ideal FF-NN of eq. 10: c = [1, k_v/k_p, J/k_p]
        ff.w1.zero_()
        ff.w2.zero_()
        ff.w1[0, 0] = torch.tensor([1.0, kv / kp, 0.149 / kp], dtype=F64)
        ff.w2[0, 0] = 1.0
    ctrl = FNNController(ff, FNGS(1, kp=2.0, ki=1.0, kv=0.1, dt=2e-3), mode="servo", nominal=one_link)
    with torch.no_grad():
        traj = simulate(plant, ctrl, ref, dt=1e-3)
    torch.testing.assert_close(traj.u, traj.info["u_ff"] + traj.info["u_fb"], rtol=0, atol=0)
    with torch.no_grad():
        torch.testing.assert_close(traj.info["u_ff"], ff(ref.q, ref.qd, ref.qdd), rtol=1e-13, atol=1e-15)
    assert float(traj.info["u_fb"].abs().max()) > 0
    assert float(traj.error.abs().max()) < 0.05 * 0.2  # the inverse model tracks the 0.2 rad, 5 rad/s sine


# -- argument errors ------------------------------------------------------------------------------------
def test_fnn_controller_argument_errors(two_link, one_link):
    with pytest.raises(ValueError,
                       match=r"parts disagree on the number of joints: \{'feedback': 2, 'feedforward': 1\}"):
        FNNController(FFNN(1), FNGS(2, dt=2e-3))
    with pytest.raises(ValueError, match=r"parts disagree on the number of joints: \{'feedback': 1, 'nominal': 2\}"):
        FNNController(None, FNGS(1, dt=2e-3), nominal=two_link)
    with pytest.raises(ValueError, match=r"\{'feedback': 2, 'feedforward': 2, 'nominal': 1\}"):
        FNNController(FFNN(2), FNGS(2, dt=2e-3), nominal=one_link)
    with pytest.raises(ValueError, match='unknown mode "position"; choose one of torque, servo'):
        FNNController(FFNN(2), FNGS(2, dt=2e-3), mode="position")
    with pytest.raises(ValueError, match="nominal_bias=True needs a nominal model"):
        FNNController(FFNN(2), FNGS(2, dt=2e-3), nominal_bias=True)
    with pytest.raises(ValueError, match="feedback must provide compensate"):
        FNNController(FFNN(1), PID(1.0, dof=1, dt=2e-3))
    with pytest.raises(ValueError, match="nominal must be a RobotModel or None, got str"):
        FNNController(FFNN(2), FNGS(2, dt=2e-3), nominal="two_link")


def test_simulate_refuses_controller_of_other_dof(one_link):
    plant = make_plant(one_link)
    ref = sine(time_grid(0.01, 2e-3), dof=1)
    ref2 = sine(time_grid(0.01, 2e-3), dof=2)
    with pytest.raises(ValueError, match="reference has 2 joints"):
        simulate(plant, FNNController(None, FNGS(2, dt=2e-3)), ref2)
    with pytest.raises(ValueError, match="controller integrates with dt = 0.001"):
        simulate(plant, FNNController(None, FNGS(1, dt=1e-3)), ref)


# -- TunablePID -----------------------------------------------------------------------------------------
def test_tunable_pid_matches_pid_and_gains_are_squares():
    tp = TunablePID([1.0, 4.0], [0.5, 0.0], [0.2, 0.3], dt=0.01, feedforward="position")
    pid = PID([1.0, 4.0], [0.5, 0.0], [0.2, 0.3], dt=0.01, feedforward="position")
    g = torch.Generator().manual_seed(0)
    sa, sb = tp.init_state(), pid.init_state()
    for _ in range(4):
        ref = tuple(torch.randn(2, generator=g, dtype=F64) for _ in range(3))
        meas = tuple(torch.randn(2, generator=g, dtype=F64) for _ in range(2))
        ua, sa, _ = tp(sa, ref, meas)
        ub, sb, _ = pid(sb, ref, meas)
        torch.testing.assert_close(ua, ub, rtol=1e-13, atol=1e-15)
        e, ed = ref[0] - meas[0], ref[1] - meas[1]
        with torch.no_grad():
            u_fb, _, _ = tp.compensate(sa, e, ed)  # compensate: the feedback law only, no position feed-forward
            kp, ki, kd = tp.gains
            torch.testing.assert_close(u_fb, kp * e + ki * sa["integral"] + kd * ed, rtol=1e-13, atol=1e-15)
        assert tp.feedforward == "position"
    with torch.no_grad():
        tp.gain_weight.copy_(torch.tensor([[-1.0, 2.0], [-0.5, 0.1], [3.0, -3.0]], dtype=F64))
    assert torch.all(tp.gains >= 0)


@pytest.mark.parametrize("kwargs, message", [
    (dict(kp=-1.0, dof=1), "kp must be >= 0"),
    (dict(kp=[1.0, 2.0], ki=[-1.0, 0.0]), "ki must be >= 0"),
    (dict(kp=[1.0, 2.0], kd=[0.0, -0.1]), "kd must be >= 0"),
    (dict(kp=1.0), "kp is a scalar; give dof="),
    (dict(kp=[1.0, 2.0], ki=[1.0, 2.0, 3.0]), "ki must be a number or a sequence of 2 gains"),
    (dict(kp=1.0, dof=1, dt=0.0), "control period dt must be a positive number"),
    (dict(kp=1.0, dof=1, feedforward="velocity"), 'unknown feedforward "velocity"'),
])
def test_tunable_pid_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TunablePID(**{"dt": 2e-3, **kwargs})  # the period where the case gives none


# -- serialization (TunablePID; generic refusals) -------------------------------------------------------
def test_tunable_pid_roundtrip_identical_outputs(tmp_path):
    tp = TunablePID([1.0, 4.0], [0.5, 0.7], [0.2, 0.3], dt=0.004, feedforward="position", integral_limit=0.3,
                    output_limit=9.0)
    with torch.no_grad():
        tp.gain_weight.mul_(torch.tensor([[1.1], [0.9], [1.3]], dtype=F64))
    path = tmp_path / "pid.pt"
    torch.save(controller_to_dict(tp), path)
    loaded = controller_from_dict(torch.load(path, weights_only=True), kind="pid", dof=2)
    assert isinstance(loaded, TunablePID) and loaded.model_args() == tp.model_args()
    assert torch.equal(loaded.gain_weight, tp.gain_weight)
    g = torch.Generator().manual_seed(3)
    sa, sb = tp.init_state(), loaded.init_state()
    with torch.no_grad():
        for _ in range(4):
            ref = tuple(torch.randn(2, generator=g, dtype=F64) for _ in range(3))
            meas = tuple(torch.randn(2, generator=g, dtype=F64) for _ in range(2))
            ua, sa, _ = tp(sa, ref, meas)
            ub, sb, _ = loaded(sb, ref, meas)
            assert torch.equal(ua, ub) and torch.equal(sa["integral"], sb["integral"])


def test_serialization_refusals():
    pid = controller_to_dict(TunablePID([1.0, 2.0], dt=2e-3))
    with pytest.raises(ValueError, match="pid controller is for 2 joints, but the robot has 6"):
        controller_from_dict(pid, dof=6)
    with pytest.raises(ValueError, match="expected a 'ffnn' controller, got 'pid'"):
        controller_from_dict(pid, kind="ffnn")
    wrong_shape = controller_to_dict(TunablePID([1.0, 2.0, 3.0], dt=2e-3))
    wrong_shape["model_args"]["dof"] = 2
    with pytest.raises(ValueError, match=r"'gain_weight' must have shape \(3, 2\), got \(3, 3\)"):
        controller_from_dict(wrong_shape)
    missing = controller_to_dict(TunablePID([1.0], dt=2e-3))
    missing["state_dict"].clear()
    with pytest.raises(ValueError, match="'gain_weight' must have shape"):
        controller_from_dict(missing)
    missing_ff = controller_to_dict(FFNN(1))
    del missing_ff["state_dict"]["input_scale"]
    with pytest.raises(ValueError, match=r"missing \['input_scale'\]"):
        controller_from_dict(missing_ff)
    with pytest.raises(ValueError, match="unknown controller kind 'mlp'"):
        controller_from_dict({"kind": "mlp", "model_args": {}, "state_dict": {}})
    with pytest.raises(ValueError, match="must be a dict with keys kind, model_args, state_dict"):
        controller_from_dict({"kind": "ffnn"})
    with pytest.raises(ValueError, match="cannot serialize Linear"):
        controller_to_dict(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="cannot serialize FNNController"):
        controller_to_dict(FNNController(None, FNGS(1, dt=2e-3)))
    with pytest.raises(ValueError, match="model_args.output_limit is a Tensor, not a plain type"):
        controller_to_dict(FNGS(1, output_limit=torch.tensor(2.0), dt=2e-3))


def test_saved_file_loads_with_weights_only():
    buf = io.BytesIO()
    torch.save({"ff": controller_to_dict(FFNN(2, activation="tanh")), "fb": controller_to_dict(FNGS(2, dt=2e-3)),
                "pid": controller_to_dict(TunablePID([1.0, 1.0], dt=2e-3))}, buf)
    buf.seek(0)
    data = torch.load(buf, weights_only=True)
    ctrl = FNNController(controller_from_dict(data["ff"], kind="ffnn", dof=2),
                         controller_from_dict(data["fb"], kind="fngs", dof=2))
    assert ctrl.dof == 2
    assert isinstance(controller_from_dict(data["pid"]), TunablePID)
