"""The stage-2 training recipe: relative loss, learning-rate schedule, held-out best epoch, paper protocol.

Closed forms where there are any (the schedule, the relative loss); the best-epoch selection is checked
by recomputing the validation loss of the saved weights independently of the run.
"""

from __future__ import annotations

import math

import pytest
import torch
from test_train import SMOKE, accumulator, compose_train, plain, report, train_py

from fnn_torch.control.proposed import FNNController, NoFeedback
from fnn_torch.control.registry import build_ffnn, compared_controllers
from fnn_torch.eval.evaluation import scenario_reference
from fnn_torch.learn.training import ClosedLoopTrainer, closed_loop_loss, learning_rate, reference_size
from fnn_torch.run.checkpoint import load_checkpoint
from fnn_torch.run.config import validate
from fnn_torch.run.experiment import build_experiment, build_scenario
from fnn_torch.run.serialization import controller_from_dict
from fnn_torch.run.stages import VALIDATION_SEED, Plan, _training_set, rollout_options, validation_set
from fnn_torch.sim.rollout import Trajectory


# -- learning-rate schedule -------------------------------------------------------------------------
def test_cosine_schedule_closed_form():
    lr, final, epochs = 0.05, 0.1, 11
    assert learning_rate(lr, 0, epochs, "cosine", final) == pytest.approx(lr)
    assert learning_rate(lr, epochs - 1, epochs, "cosine", final) == pytest.approx(lr * final)
    assert learning_rate(lr, 5, epochs, "cosine", final) == pytest.approx(lr * (final + (1 - final) / 2))
    for e in range(epochs):
        expected = lr * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * e / (epochs - 1))))
        assert learning_rate(lr, e, epochs, "cosine", final) == pytest.approx(expected, rel=1e-14)
    rates = [learning_rate(lr, e, epochs, "cosine", final) for e in range(epochs)]
    assert all(a > b for a, b in zip(rates, rates[1:]))  # strictly decreasing
    assert all(learning_rate(lr, e, epochs, "constant", final) == lr for e in range(epochs))
    with pytest.raises(ValueError, match="lr_schedule is 'step'; choose one of constant, cosine"):
        learning_rate(lr, 0, epochs, "step")


# -- relative loss -----------------------------------------------------------------------------------
def _trajectory(q_ref: torch.Tensor, q: torch.Tensor) -> Trajectory:
    z = torch.zeros_like(q)
    return Trajectory(torch.arange(q.shape[0], dtype=q.dtype) * 0.01, q, z, z, q_ref, z, z, z, z, q)


def test_relative_loss_divides_each_reference_by_its_own_size():
    t = torch.linspace(0, 2 * math.pi, 201, dtype=torch.float64)
    small, big = 0.01 * torch.sin(t), 0.5 * (t > 1).double()  # a 0.01 rad sine, a 0.5 rad step
    q_ref = torch.stack([small, big], -1)[:, :, None]  # (T, 2 references, 1 joint)
    error = torch.stack([1e-3 * torch.cos(t), 1e-2 * torch.ones_like(t)], -1)[:, :, None]
    traj = _trajectory(q_ref, q_ref - error)
    size = torch.tensor([0.01, 0.25], dtype=torch.float64)  # half the range: the amplitude, half the step
    assert torch.allclose(reference_size(q_ref)[:, 0], size, rtol=1e-6)
    relative = 0.5 * ((error[:, :, 0] / size) ** 2).mean()
    assert float(closed_loop_loss(traj, loss="relative")) == pytest.approx(float(relative), rel=1e-5)
    assert float(closed_loop_loss(traj)) == pytest.approx(float(0.5 * error.pow(2).mean()), rel=1e-12)
    # the absolute loss is dominated by the big reference, the relative one by the small sine's 10 % error
    parts = 0.5 * ((error[:, :, 0] / size) ** 2).mean(0)
    assert parts[0] > parts[1]
    with pytest.raises(ValueError, match="loss is 'huber'; choose one of absolute, relative"):
        closed_loop_loss(traj, loss="huber")


def test_reference_size_has_a_floor():
    still = torch.zeros(10, 3, 2, dtype=torch.float64)
    assert torch.equal(reference_size(still), torch.full((3, 2), 1e-3, dtype=torch.float64))


# -- the training and validation sets ----------------------------------------------------------------
def _experiment(*overrides):
    return build_experiment(validate(plain(compose_train(*SMOKE, *overrides))))


def test_validation_set_is_held_out_from_every_training_epoch():
    exp = _experiment("task.batch=4", "task.val_batch=4", "task.horizon=1.0")
    val_plant, val_ref = validation_set(exp)
    assert val_ref.batch_size == 4 and val_plant.batch_shape == (4,)
    for offset in (0, 50_000, 70_000):  # main controller, PID and fuzzy PID baselines
        plants, refs = _training_set(exp, offset)
        for epoch in (0, 1, 49):
            gap = (refs(epoch).q - val_ref.q).abs().amax((0, 2))
            assert float(gap.min()) > 1e-6, (offset, epoch)
    # the same set for every controller of the run, fixed by the seed
    again = validation_set(exp)[1]
    assert torch.equal(again.q, val_ref.q)
    assert VALIDATION_SEED > 70_000 + 10_000  # no training epoch (of fewer than 10 000) draws its seed


def test_paper_protocol_trains_on_the_scenario_target_on_the_true_plant():
    exp = _experiment("task=paper_protocol", "scenario=case3_step")
    assert exp.config["task"]["protocol"] == "paper"
    plants, refs = _training_set(exp, 0)
    target = scenario_reference(build_scenario(exp.config["scenario"]), exp.dof, exp.control_dt, exp.dtype,
                                exp.device, robot=exp.nominal)
    for epoch in (0, 7):
        assert torch.equal(refs(epoch).q, target.q) and plants(epoch) is exp.plant
    assert validation_set(exp) is None


def test_paper_protocol_applies_the_scenario_payload():
    exp = _experiment("task=paper_protocol", "robot=puma560", "experiment=paper_experiment",
                      "scenario=experiment_payload")
    plant = _training_set(exp, 0)[0](0)
    assert plant is not exp.plant
    assert float(plant.robot.mass.sum() - exp.plant.robot.mass.sum()) == pytest.approx(1.0)


# -- the FF-NN alone ---------------------------------------------------------------------------------
def test_ffnn_alone_outputs_the_feedforward_exactly():
    exp = _experiment()
    ffnn = build_ffnn(exp.config["controller"]["ffnn"], exp.dof, seed=3)
    ctrl = FNNController(ffnn, NoFeedback(exp.dof, exp.control_dt), mode="servo")
    g = torch.Generator().manual_seed(0)
    ref = tuple(torch.randn(5, exp.dof, generator=g, dtype=torch.float64) for _ in range(3))
    meas = tuple(torch.randn(5, exp.dof, generator=g, dtype=torch.float64) for _ in range(2))
    u, state, info = ctrl(ctrl.init_state((5,)), ref, meas)
    assert torch.equal(u, ffnn(*ref)) and state == {}
    table = compared_controllers(exp.config, exp.nominal, exp.plant, exp.timing, None, ffnn, None)
    assert "ffnn" in table and "ffnn_pid" not in table  # the ablation needs a tuned PID


# -- a whole run: the best epoch, the tuned fuzzy PID ------------------------------------------------
@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("recipe") / "run"
    proc = train_py(*SMOKE, "trainer.fngs.epochs=6", "trainer.pid.epochs=3", "trainer.val_every=2",
                    "trainer.lr_schedule=cosine", run_dir=run)
    assert proc.returncode == 0, report(proc)
    return run, proc


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_the_checkpoint_holds_the_epoch_best_on_the_validation_set(smoke_run):
    run, proc = smoke_run
    data = load_checkpoint(run / "checkpoints" / "fngs.pt")
    best_epoch, val_loss = data["metrics"]["best_epoch"], data["metrics"]["val_loss"]
    assert 0 <= best_epoch <= 6 and f"kept epoch {best_epoch} of 6" in proc.stdout
    # recompute the held-out loss of the saved weights, independently of the run
    exp = build_experiment(validate(data["config"]))
    ffnn = controller_from_dict(load_checkpoint(run / "checkpoints" / "ffnn.pt"), kind="ffnn")
    main, fngs = exp.build_controller("fnn", exp.config["controller"], ffnn.requires_grad_(False))
    fngs.load_state_dict(controller_from_dict(data, kind="fngs").state_dict())
    t = exp.config["trainer"]
    trainer = ClosedLoopTrainer(main, list(fngs.parameters()), None, None, rollout=rollout_options(exp, False),
                                loss=t["loss"])
    assert trainer.validation_loss(*validation_set(exp))["loss"] == pytest.approx(val_loss, rel=1e-10)
    # ... and it is the lowest of the logged validation curve (epochs 0, 2, 4 before their step, 6 after the last)
    plan = Plan(ffnn=t["ffnn"]["iterations"], main=6, tuned={"pid": 3, "fgs_pid": 3})
    curve = {e.step - plan.first_step("main"): e.value for e in accumulator(run / "tb").Scalars("val/fngs_loss")}
    assert sorted(curve) == [0, 2, 4, 6]
    assert min(curve, key=curve.get) == best_epoch
    assert curve[best_epoch] == pytest.approx(val_loss, rel=1e-6)  # TensorBoard stores float32


def test_the_fuzzy_pid_baseline_is_tuned_and_compared(smoke_run):
    run, proc = smoke_run
    data = load_checkpoint(run / "checkpoints" / "fgs_pid.pt")
    tuned = controller_from_dict(data, kind="fgs_pid")
    exp = build_experiment(validate(data["config"]))
    initial, _ = exp.build_controller("fgs_pid", exp.config["baselines"]["fgs_pid"])
    moved = not torch.equal(tuned.gain_weight, initial.gain_weight)
    assert moved == (data["metrics"]["best_epoch"] > 0)  # the initial weights only if they were the best
    assert all(e.value > 0 for e in accumulator(run / "tb").Scalars("fgs_pid/grad_norm"))
    assert data["train_state"] == {"stage": "fgs_pid", "epoch": 3}
    rows = [line.split("|")[1].strip() for line in (run / "eval.md").read_text().splitlines() if line.startswith("| ")]
    assert rows[1:] == ["fnn", "pid", "fgs_pid", "ctc", "mrgs", "ffnn_pid", "ffnn"]
    steps = [e.step for e in accumulator(run / "tb").Scalars("fgs_pid/loss")]
    plan = Plan(ffnn=exp.config["trainer"]["ffnn"]["iterations"], main=6, tuned={"pid": 3, "fgs_pid": 3})
    assert steps == [plan.first_step("fgs_pid") + e for e in range(3)]  # after the PID's on the shared axis


def test_lr_follows_the_schedule_on_tensorboard(smoke_run):
    run, _ = smoke_run
    data = load_checkpoint(run / "checkpoints" / "fngs.pt")
    t = data["config"]["trainer"]
    logged = [e.value for e in accumulator(run / "tb").Scalars("fngs/lr")]
    expected = [learning_rate(t["fngs"]["lr"], e, 6, "cosine", t["lr_final"]) for e in range(6)]
    assert logged == pytest.approx(expected, rel=1e-6)


def test_the_sweep_objective_is_the_held_out_loss_not_an_evaluation_rmse(smoke_run):
    """What train.py returns (an Optuna sweep minimises it) and logs as hparam/val_loss: the main controller's
    validation loss; the evaluation RMSE is logged apart, for reading only."""
    run, _ = smoke_run
    val_loss = load_checkpoint(run / "checkpoints" / "fngs.pt")["metrics"]["val_loss"]
    hp = accumulator(run / "tb" / "hparams")
    (objective,) = hp.Scalars("hparam/val_loss")
    (eval_rmse,) = hp.Scalars("hparam/eval_rmse")
    assert objective.value == pytest.approx(val_loss, rel=1e-6)
    assert eval_rmse.value != pytest.approx(val_loss, rel=1e-3)
