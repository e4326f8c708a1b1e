"""The converge profile: the plateau rule on scripted validation losses, phase switching, the step
cap, the training report, resuming an interrupted run bit-identically, option checks, and the
train_stride protocol field."""

from __future__ import annotations

import math
import signal
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from benchmark import converge
from benchmark.contracts import FitContext
from benchmark.errors import BenchError
from benchmark.interrupt import Interrupted, StopRequest, graceful_stop
from benchmark.protocol import Protocol
from benchmark.windowing import split_sets
from tests.test_training import PROTOCOL, TRAIN, VAL, SignalledAt, TinyModel, params, same_params


def converge_model(workdir=None, **options) -> TinyModel:
    rule = {"eval_every": "2", "patience": "6", "max_steps": "40", "max_pretrain_steps": "10",
            "max_val_batches": "1"}
    return TinyModel(FitContext(PROTOCOL, profile="converge", workdir=workdir, progress=False,
                                options={**rule, **options}))


class Scripted:
    """Stands in for a predictor whose validation losses follow a script."""

    name = "scripted"

    def __init__(self, losses):
        self.losses = list(losses)
        self.network = torch.nn.Linear(1, 1)

    def evaluate_loss(self, *args):
        return self.losses.pop(0)


def play(losses, hp, step_every):
    """Run `evaluation` after every `step_every` steps until it stops; the final state."""
    predictor = Scripted(losses)
    state = converge.ConvergeState(phase=converge.phases_of(hp)[0])
    run = SimpleNamespace(best_network=None, n_batches=10)
    while state.stop_reason is None and predictor.losses:
        state.step += step_every
        converge.evaluation(predictor, state, None, hp, run, lr=1e-3)
    return state


RULE = {**converge.CONVERGE_RULE, "batch_size": 8, "eval_every": 1, "patience": 3, "max_steps": 100,
        "max_pretrain_steps": 50, "min_rel_improvement": 0.1}


def test_improvement_is_relative_to_the_magnitude_of_the_best_loss():
    assert converge.improves(5.0, math.inf, 0.1)
    assert converge.improves(8.9, 10.0, 0.1) and not converge.improves(9.1, 10.0, 0.1)
    # negative NLL: -11.1 beats -10 by more than 10 % of |-10|, -10.9 does not
    assert converge.improves(-11.1, -10.0, 0.1) and not converge.improves(-10.9, -10.0, 0.1)


def test_last_phase_stops_when_patience_has_passed_since_its_best():
    # best at step 2 (8.0); 7.5 at step 3 is not 10 % better; steps 3, 4, 5 without improvement
    state = play([10.0, 8.0, 7.5, 7.9, 7.7, 1.0], {**RULE, "pretrain_epochs": 0}, step_every=1)
    assert state.stop_reason == "converged"
    assert state.step == 5 and state.best_step == 2 and state.best_loss == 8.0
    assert [c["improved"] for c in state.curve] == [True, True, False, False, False]


def test_mse_phase_switches_to_nll_and_the_best_restarts():
    hp = {**RULE, "pretrain_epochs": 5}
    # mse: 10 (best), 9.5, 9.5, 9.5 -> plateau at step 4; nll starts fresh at a higher value
    state = play([10.0, 9.5, 9.5, 9.5, 50.0, 40.0, 39.0, 39.0, 39.0], hp, step_every=1)
    assert [p["phase"] for p in state.phases] == ["mse"]
    assert state.phases[0] == {"phase": "mse", "steps": 4, "ended": "converged", "best_step": 1,
                               "best_val_loss": 10.0}
    assert state.phase == "nll" and state.phase_start == 4
    assert state.stop_reason == "converged" and state.best_step == 6 and state.best_loss == 40.0


def test_pretraining_cap_and_total_cap():
    hp = {**RULE, "pretrain_epochs": 5, "max_pretrain_steps": 4, "max_steps": 8, "patience": 100}
    state = play([10.0 - i for i in range(20)], hp, step_every=2)
    assert state.phases[0]["ended"] == "capped" and state.phases[0]["steps"] == 4
    assert state.stop_reason == "capped" and state.step == 8


def test_converge_fit_records_its_report_and_respects_the_cap():
    model = converge_model().fit(TRAIN, VAL)
    report = model.training_report()
    assert report["profile"] == "converge" and report["stop_reason"] in ("converged", "capped")
    assert report["steps"] <= 40 and (report["steps"] < 40) == (report["stop_reason"] == "converged")
    assert [c["step"] for c in report["curve"]] == list(range(2, report["steps"] + 1, 2))
    assert report["phases"][0]["phase"] == "mse"          # TinyModel's recipe pre-trains with MSE
    assert report["rule"]["patience"] == 6 and report["published"]["lr"] == 1e-2
    assert report["epochs"] == pytest.approx(report["steps"] * 16 / len(TRAIN), abs=1e-4)
    # the kept network is the last improving evaluation of the last phase
    last = [c for c in report["curve"] if c["phase"] == report["phases"][-1]["phase"]]
    assert report["best_step"] == [c["step"] for c in last if c["improved"]][-1]


class Interrupt(Exception):
    pass


class StopsAt(TinyModel):
    stop_at = 7

    def train_step(self, inputs, optimizer, phase, grad_clip):
        self.steps_taken = getattr(self, "steps_taken", 0) + 1
        if self.steps_taken == self.stop_at:
            raise Interrupt
        return super().train_step(inputs, optimizer, phase, grad_clip)


def test_an_interrupted_converge_run_resumes_bit_identically(tmp_path):
    options = {"eval_every": "2", "patience": "6", "max_steps": "14", "max_pretrain_steps": "6",
               "max_val_batches": "1"}
    ctx = FitContext(PROTOCOL, profile="converge", workdir=tmp_path, progress=False, options=options)
    with pytest.raises(Interrupt):
        StopsAt(ctx).fit(TRAIN, VAL)
    resumed = TinyModel(ctx).fit(TRAIN, VAL)
    assert resumed.resumed_from_epoch == 6                 # the checkpoint of the step-6 evaluation
    uninterrupted = TinyModel(FitContext(PROTOCOL, profile="converge", progress=False, options=options))
    uninterrupted.fit(TRAIN, VAL)
    assert same_params(params(resumed), params(uninterrupted))
    a, b = resumed.training_report(), uninterrupted.training_report()
    assert [c["val_loss"] for c in a["curve"]] == [c["val_loss"] for c in b["curve"]]
    assert a["stop_reason"] == b["stop_reason"] and a["steps"] == b["steps"]


@pytest.mark.parametrize("at", [7, 4])          # mid-epoch; an epoch's last batch (4 batches of 16)
def test_a_signal_stops_at_the_step_under_way_and_resuming_loses_nothing(tmp_path, at):
    options = {"eval_every": "3", "patience": "6", "max_steps": "14", "max_pretrain_steps": "6",
               "max_val_batches": "1"}
    ctx = FitContext(PROTOCOL, profile="converge", workdir=tmp_path, progress=False, options=options)
    before = signal.getsignal(signal.SIGTERM)
    stopped = type("Stopped", (SignalledAt,), {"at": at, "signum": signal.SIGTERM})(ctx)
    with pytest.raises(Interrupted, match=f"stopped by SIGTERM at step {at} of at most 14") as caught:
        stopped.fit(TRAIN, VAL)
    assert caught.value.exit_code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before                # the handler is put back
    resumed = TinyModel(ctx).fit(TRAIN, VAL)
    assert resumed.resumed_from_epoch == at                          # not the last evaluation's step
    uninterrupted = TinyModel(FitContext(PROTOCOL, profile="converge", progress=False, options=options))
    uninterrupted.fit(TRAIN, VAL)
    assert same_params(params(resumed), params(uninterrupted))
    a, b = resumed.training_report(), uninterrupted.training_report()
    assert [c["val_loss"] for c in a["curve"]] == [c["val_loss"] for c in b["curve"]]
    assert [c["train_loss"] for c in a["curve"]] == [c["train_loss"] for c in b["curve"]]
    assert a["stop_reason"] == b["stop_reason"] and a["steps"] == b["steps"]


def test_a_second_ctrl_c_stops_at_once_a_repeated_request_does_not():
    request = StopRequest()
    request.handle(signal.SIGINT, None)
    assert request.requested == "SIGINT" and StopRequest().requested == "SIGINT"     # one per process
    request.handle(signal.SIGTERM, None)            # a sweep forwarding the request: still graceful
    with pytest.raises(KeyboardInterrupt):
        request.handle(signal.SIGINT, None)
    stopped = request.stopped("stopped by {by}")
    assert str(stopped) == "stopped by SIGINT" and stopped.exit_code == 130
    assert request.requested is None                # consumed: the process may train again
    request.handle(signal.SIGTERM, None)
    request.handle(signal.SIGINT, None)             # the Ctrl-C that the forwarded SIGTERM overtook
    assert request.requested == "SIGTERM"
    assert request.stopped("{by}").exit_code == 143 and request.requested is None


def test_graceful_stop_outside_the_main_thread_leaves_the_signals_alone():
    seen = []

    def body():
        with graceful_stop() as request:
            seen.append((request.requested, signal.getsignal(signal.SIGTERM)))

    before = signal.getsignal(signal.SIGTERM)
    worker = threading.Thread(target=body)
    worker.start()
    worker.join()
    assert seen == [(None, before)]


def test_converge_options_are_checked():
    with pytest.raises(BenchError, match="only under --profile converge"):
        TinyModel(FitContext(PROTOCOL, progress=False, options={"patience": "5"})).settings()
    with pytest.raises(BenchError, match="patience=0.*: expected an integer >= 1"):
        converge_model(patience="0").settings()
    with pytest.raises(BenchError, match="max_pretrain_steps"):
        converge_model(max_pretrain_steps="40").settings()
    with pytest.raises(BenchError, match="unknown profile"):
        TinyModel(FitContext(PROTOCOL, profile="forever", progress=False)).settings()


def test_epoch_profiles_report_a_fixed_schedule():
    model = TinyModel(FitContext(PROTOCOL, progress=False)).fit(TRAIN, VAL)
    report = model.training_report()
    assert report["stop_reason"] == "fixed schedule" and report["epochs"] == 3
    assert report["steps"] == 3 * 4                         # 64 samples / batch 16, three epochs


def test_train_stride_keeps_every_kth_frame_of_the_train_split_only(ngsim_dir):
    from benchmark.data.ngsim import NgsimAdapter
    from benchmark.windowing import build_index

    tracks, index = build_index(NgsimAdapter().load(ngsim_dir, {}, progress=False), Protocol())
    full = split_sets(tracks, index, Protocol())
    strided = split_sets(tracks, index, Protocol(train_stride=5))
    frames = tracks.frame[index.row[full["train"].positions]]
    expected = full["train"].positions[frames % 5 == 0]
    assert np.array_equal(strided["train"].positions, expected) and 0 < len(expected) < len(frames)
    for name in ("val", "test"):
        assert np.array_equal(strided[name].positions, full[name].positions)
    with pytest.raises(BenchError, match="train_stride"):
        Protocol(train_stride=0)


def test_a_converge_run_stores_its_training_report_in_the_result(ngsim_dir, tmp_path):
    import json

    from benchmark.runner import RunConfig, run

    sets = {"cslstm.eval_every": "2", "cslstm.patience": "4", "cslstm.max_steps": "8",
            "cslstm.max_pretrain_steps": "4", "cslstm.max_val_batches": "1", "cslstm.batch_size": "32",
            "cslstm.hidden_scale": "0.25"}
    result = run(RunConfig(models=["cslstm"], dataset="ngsim", data_dir=str(ngsim_dir), profile="converge",
                           sets=sets, progress=False, n_boot=5, out=tmp_path / "runs"))[0]
    [path] = (tmp_path / "runs").glob("*__converge__seed0.json")
    stored = json.loads(path.read_text())
    assert stored["training"] == json.loads(json.dumps(result["training"]))
    training = stored["training"]
    assert training["profile"] == "converge" and training["stop_reason"] in ("converged", "capped")
    assert training["steps"] <= 8 and [c["step"] for c in training["curve"]][:2] == [2, 4]


def test_test_stride_keeps_every_kth_frame_of_the_test_split_only(ngsim_dir):
    from benchmark.data.ngsim import NgsimAdapter
    from benchmark.windowing import build_index

    tracks, index = build_index(NgsimAdapter().load(ngsim_dir, {}, progress=False), Protocol())
    full = split_sets(tracks, index, Protocol())
    strided = split_sets(tracks, index, Protocol(test_stride=4))
    frames = tracks.frame[index.row[full["test"].positions]]
    assert np.array_equal(strided["test"].positions, full["test"].positions[frames % 4 == 0])
    for name in ("train", "val"):
        assert np.array_equal(strided[name].positions, full[name].positions)


class RecordsMode(TinyModel):
    """Records whether the network was in training mode at each optimisation step's forward."""

    def build_network(self):
        network = super().build_network()
        self.modes = []
        network.register_forward_pre_hook(lambda module, args: self.modes.append(module.training)
                                          if torch.is_grad_enabled() else None)
        return network


@pytest.mark.parametrize("profile", ["converge", "quick"])
def test_every_training_step_runs_in_training_mode(profile):
    """The validation passes put the network in eval mode; a training step after one must not stay
    there (a maneuver model then decodes every mode in training, and cuDNN refuses the backward)."""
    options = {"eval_every": "2", "patience": "6", "max_steps": "8", "max_pretrain_steps": "4",
               "max_val_batches": "1"} if profile == "converge" else {}
    model = RecordsMode(FitContext(PROTOCOL, profile=profile, progress=False, options=options)).fit(TRAIN, VAL)
    assert len(model.modes) >= 8 and all(model.modes)


@pytest.mark.parametrize("name", ["cslstm", "slstm"])
def test_models_without_mode_dependent_layers_train_the_same_bits_in_eval_mode(name, one_thread):
    """Why the converge results trained before the fix above stand: these networks have no dropout,
    normalisation or mode switch, so a step in eval mode computes the same loss and gradients, bit
    for bit, as in training mode (CPU). CS-LSTM(M), and BAT since its network version 3, decode
    every mode in eval mode and the true one only in training mode: not the same bits."""
    import copy

    from benchmark import registry
    from benchmark.testing import synthetic_batch
    from benchmark.training import TensorBatch

    protocol = Protocol()
    predictor = registry.model(name)(FitContext(protocol, profile="converge", progress=False))
    network = predictor.build_network()
    batch = TensorBatch.from_batch(synthetic_batch(32, protocol, seed=1), "cpu")
    grads = {}
    for mode in ("train", "eval"):
        copy_ = copy.deepcopy(network)
        getattr(copy_, mode)()
        loss = predictor.loss(copy_(batch), batch, "nll")
        loss.backward()
        grads[mode] = [float(loss)] + [q.grad for q in copy_.parameters() if q.grad is not None]
    assert grads["train"][0] == grads["eval"][0]
    assert all(torch.equal(a, b) for a, b in zip(grads["train"][1:], grads["eval"][1:], strict=True))
