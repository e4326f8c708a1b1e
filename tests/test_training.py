"""The shared torch trainer: losses against closed forms, phases, scheduler, best-epoch choice,
train fraction, checkpoints and resuming after a real SIGKILL."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal
from torch import nn

from benchmark.checkpoints import saved_progress
from benchmark.contracts import FitContext, Prediction
from benchmark.errors import BenchError
from benchmark.interrupt import Interrupted
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_split
from benchmark.training import (
    NetOutput,
    TensorBatch,
    TorchPredictor,
    bivariate_log_density,
    masked_mse,
    masked_nll,
    net_output_to_prediction,
    training_subset,
)
from tests.fixture_tools import loss_targets

PROTOCOL = Protocol()
HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


# ----------------------------------------------------------------------------------------------
# A tiny model: a linear map from the flattened ego history to a unimodal Gaussian per step


STEP_SLEEP = 0.0   # seconds per training batch; set only in the subprocess of the kill test


class TinyNet(nn.Module):
    def __init__(self, hist_len: int, fut_len: int):
        super().__init__()
        self.fut_len = fut_len
        self.linear = nn.Linear(hist_len * 2, fut_len * 5)

    def forward(self, inputs: TensorBatch) -> NetOutput:
        raw = self.linear(0.1 * inputs.hist.flatten(1)).view(-1, 1, self.fut_len, 5)
        sigma = nn.functional.softplus(raw[..., 2:4]) + 0.5
        return NetOutput(raw[..., :2], sigma, 0.5 * torch.tanh(raw[..., 4]),
                         torch.zeros(len(raw), 1))


class TinyModel(TorchPredictor):
    name = "tiny"
    option_defaults: ClassVar[dict] = {}

    def build_network(self):
        return TinyNet(self.context.protocol.hist_len, self.context.protocol.fut_len)

    def hyperparameters(self):
        return {"lr": 1e-2, "batch_size": 16, "pretrain_epochs": 1, "epochs": 3}

    def loss(self, out, inputs, phase):
        if STEP_SLEEP and self.network.training:
            time.sleep(STEP_SLEEP)   # slows the subprocess run so that it can be killed mid-way
        return super().loss(out, inputs, phase)


def tiny(workdir=None, seed=0, **options) -> TinyModel:
    return TinyModel(FitContext(PROTOCOL, seed=seed, workdir=workdir, progress=False, options=options))


def params(model: TorchPredictor) -> dict:
    return {k: v.clone() for k, v in model.network.state_dict().items()}


def same_params(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


TRAIN, VAL = synthetic_split(64, PROTOCOL, seed=1), synthetic_split(32, PROTOCOL, seed=2)


# ----------------------------------------------------------------------------------------------
# Losses


def test_bivariate_log_density_matches_scipy():
    rng = np.random.default_rng(0)
    mu, target = rng.normal(0, 2, (6, 2)), rng.normal(0, 2, (6, 2))
    sigma, rho = rng.uniform(0.3, 3, (6, 2)), rng.uniform(-0.9, 0.9, 6)
    got = bivariate_log_density(*(torch.tensor(a) for a in (mu, sigma, rho, target))).numpy()
    for i in range(6):
        cov = np.array([[sigma[i, 0] ** 2, rho[i] * sigma[i, 0] * sigma[i, 1]],
                        [rho[i] * sigma[i, 0] * sigma[i, 1], sigma[i, 1] ** 2]])
        assert got[i] == pytest.approx(multivariate_normal(mu[i], cov).logpdf(target[i]), rel=1e-10)


def _output(mu, sigma, rho, log_probs, **kw):
    return NetOutput(*(torch.tensor(a, dtype=torch.float64) for a in (mu, sigma, rho, log_probs)), **kw)


def test_masked_nll_mixture_and_mask_against_hand_computation():
    rng = np.random.default_rng(1)
    B, K, T = 3, 2, 4
    mu, sigma = rng.normal(0, 1, (B, K, T, 2)), rng.uniform(0.5, 2, (B, K, T, 2))
    rho, fut = rng.uniform(-0.5, 0.5, (B, K, T)), rng.normal(0, 1, (B, T, 2))
    weights = np.array([[0.3, 0.7], [0.5, 0.5], [0.9, 0.1]])
    mask = np.ones((B, T), bool)
    mask[0, 2:] = False
    out = _output(mu, sigma, rho, np.log(weights))
    inputs = loss_targets(torch.tensor(fut), torch.tensor(mask))
    expected = []
    for b, t in zip(*np.nonzero(mask), strict=True):
        logs = [np.log(weights[b, k]) + multivariate_normal(
            mu[b, k, t], [[sigma[b, k, t, 0] ** 2, rho[b, k, t] * sigma[b, k, t].prod()],
                          [rho[b, k, t] * sigma[b, k, t].prod(), sigma[b, k, t, 1] ** 2]]).logpdf(fut[b, t])
                for k in range(K)]
        expected.append(-logsumexp(logs))
    assert float(masked_nll(out, inputs)) == pytest.approx(np.mean(expected), rel=1e-10)


def test_masked_mse_scores_the_true_maneuver_mode_on_unmasked_steps():
    fut = np.zeros((2, 3, 2))
    mu = np.zeros((2, 2, 3, 2))
    mu[0, 1, :, 0] = [1.0, 2.0, 100.0]   # sample 0 is maneuver mode 1; step 2 is masked
    mu[1, 0, :, 1] = [3.0, 0.0, 0.0]     # sample 1 is maneuver mode 0
    mu[1, 1] = 50.0                      # never scored
    mask = np.array([[True, True, False], [True, True, True]])
    out = _output(mu, np.ones_like(mu), np.zeros(mu.shape[:3]), np.log(np.full((2, 2), 0.5)),
                  mode_maneuvers=torch.tensor([[0, 0], [1, 0]]))
    inputs = loss_targets(torch.tensor(fut), torch.tensor(mask), torch.tensor([1, 0]), torch.tensor([0, 0]))
    assert float(masked_mse(out, inputs)) == pytest.approx((1 + 4 + 9) / 5)


def test_missing_maneuver_mode_is_a_bench_error():
    out = _output(np.zeros((1, 1, 2, 2)), np.ones((1, 1, 2, 2)), np.zeros((1, 1, 2)), np.zeros((1, 1)),
                  mode_maneuvers=torch.tensor([[0, 0]]))
    inputs = loss_targets(torch.zeros(1, 2, 2), torch.ones(1, 2, dtype=torch.bool),
                          torch.tensor([2]), torch.tensor([0]))
    with pytest.raises(BenchError, match="has no mode"):
        masked_mse(out, inputs)


def test_net_output_to_prediction_converts_logits_and_validates():
    out = _output(np.zeros((2, 2, 3, 2)), np.ones((2, 2, 3, 2)), np.zeros((2, 2, 3)),
                  np.log([[0.25, 0.75], [0.5, 0.5]]),
                  lat_logits=torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0]]))
    pred = net_output_to_prediction(out)
    assert isinstance(pred, Prediction)
    np.testing.assert_allclose(pred.probs, [[0.25, 0.75], [0.5, 0.5]])
    np.testing.assert_allclose(pred.lat_probs, [[0.25, 0.75], [0.5, 0.5]])
    assert pred.lon_probs is None


def test_batch_to_tensors_dtypes():
    t = TensorBatch.from_batch(TRAIN.gather(np.arange(4)), "cpu")
    assert t.hist.dtype == torch.float32 and t.nbrs.shape == (4, 39, 16, 2)
    assert t.fut_mask.dtype == torch.bool and t.lat.dtype == torch.int64


# ----------------------------------------------------------------------------------------------
# Phases, scheduler, best epoch, train fraction, options


class PhaseRecorder(TinyModel):
    def loss(self, out, inputs, phase):
        if self.network.training:
            self.phases_seen.append((len(self.history) + 1, phase))
        return super().loss(out, inputs, phase)


def test_mse_pretraining_then_nll_phases():
    model = PhaseRecorder(FitContext(PROTOCOL, progress=False, options={"pretrain_epochs": 2, "epochs": 4}))
    model.phases_seen = []
    model.fit(TRAIN, VAL)
    assert [h["phase"] for h in model.history] == ["mse", "mse", "nll", "nll"]
    per_epoch = {}
    for epoch, phase in model.phases_seen:
        per_epoch.setdefault(epoch, set()).add(phase)
    assert per_epoch == {1: {"mse"}, 2: {"mse"}, 3: {"nll"}, 4: {"nll"}}
    assert len(model.phases_seen) == 4 * 4          # 64 samples / batch 16 = 4 batches per epoch


def test_max_train_batches_caps_each_epoch():
    model = PhaseRecorder(FitContext(PROTOCOL, progress=False, options={"max_train_batches": "2"}))
    model.phases_seen = []
    model.fit(TRAIN, VAL)
    assert len(model.phases_seen) == 3 * 2


class LrRecorder(TinyModel):
    def train_step(self, inputs, optimizer, phase, grad_clip):
        self.lrs.append(optimizer.param_groups[0]["lr"])
        return super().train_step(inputs, optimizer, phase, grad_clip)


def test_cosine_warm_restarts_follows_its_closed_form():
    lr, t0, n = 1e-2, 2, 4
    model = LrRecorder(FitContext(PROTOCOL, progress=False, options={
        "scheduler": "cosine-warm-restarts", "scheduler_t0": t0, "epochs": 3}))
    model.lrs = []
    model.fit(TRAIN, VAL)
    fractional_epochs = [e + i / n for e in range(3) for i in range(n)]
    expected = [lr * (1 + math.cos(math.pi * (f % t0) / t0)) / 2 for f in fractional_epochs]
    np.testing.assert_allclose(model.lrs, expected, rtol=1e-12)


class ScriptedValidation(TinyModel):
    """Validation losses are scripted per epoch so the best epoch is known in advance."""

    script = (0.01, 5.0, 3.0, 4.0)

    def loss(self, out, inputs, phase):
        if self.network.training:
            return super().loss(out, inputs, phase)
        return out.mu.new_tensor(self.script[len(self.history)])


def test_best_epoch_is_chosen_within_the_last_phase():
    options = {"pretrain_epochs": 1, "epochs": 4}
    model = ScriptedValidation(FitContext(PROTOCOL, progress=False, options=options)).fit(TRAIN, VAL)
    # epoch 1 (MSE, 0.01) is not comparable with NLL values; the best NLL epoch is 3 (3.0)
    assert model.best_epoch == 3
    three_epochs = ScriptedValidation(FitContext(PROTOCOL, progress=False,
                                                 options={**options, "epochs": 3})).fit(TRAIN, VAL)
    assert three_epochs.best_epoch == 3
    assert same_params(params(model), params(three_epochs))
    assert [h["val_loss"] for h in model.history] == pytest.approx(list(ScriptedValidation.script))


def test_training_subset_is_a_seeded_fraction():
    sub = training_subset(TRAIN, 0.25, seed=3)
    assert len(sub) == 16
    again = training_subset(TRAIN, 0.25, seed=3).gather(np.arange(16))
    np.testing.assert_array_equal(sub.gather(np.arange(16)).hist, again.hist)
    chosen = sub.gather(np.arange(16)).index
    assert len(set(chosen.tolist())) == 16 and chosen.max() < 64
    assert training_subset(TRAIN, 1.0, seed=3) is TRAIN
    for bad in (0.0, 1.5):
        with pytest.raises(BenchError, match="train-fraction"):
            training_subset(TRAIN, bad, seed=3)


def test_train_fraction_reduces_the_batches_per_epoch():
    model = PhaseRecorder(FitContext(PROTOCOL, progress=False, train_fraction=0.25))
    model.phases_seen = []
    model.fit(TRAIN, VAL)
    assert len(model.phases_seen) == 3 * 1          # 16 samples = one batch of 16 per epoch


def test_bad_options_and_inputs_raise_bench_errors():
    with pytest.raises(BenchError, match="unknown option"):
        tiny(hidden=3)
    with pytest.raises(BenchError, match="epochs"):
        tiny(epochs="0").fit(TRAIN, VAL)
    with pytest.raises(BenchError, match="scheduler"):
        tiny(scheduler="step").fit(TRAIN, VAL)
    with pytest.raises(BenchError, match="lr="):
        tiny(lr="fast").fit(TRAIN, VAL)
    with pytest.raises(BenchError, match="validation set is empty"):
        tiny().fit(TRAIN, synthetic_split(0, PROTOCOL))
    with pytest.raises(BenchError, match="fit or load"):
        tiny().predict(VAL.gather(np.arange(2)))


def test_fit_is_deterministic_under_a_seed_and_predicts_a_valid_prediction():
    a, b, c = tiny(seed=5).fit(TRAIN, VAL), tiny(seed=5).fit(TRAIN, VAL), tiny(seed=6).fit(TRAIN, VAL)
    assert same_params(params(a), params(b)) and not same_params(params(a), params(c))
    pred = a.predict(VAL.gather(np.arange(5)))
    assert pred.shape == (5, 1, PROTOCOL.fut_len)


# ----------------------------------------------------------------------------------------------
# Checkpoints and resume


RESUME_OPTIONS = {"epochs": 5, "pretrain_epochs": 2, "scheduler": "cosine-warm-restarts", "scheduler_t0": 2}


def run_in_subprocess(workdir: str) -> None:
    """Entry point of the subprocess that the kill test starts (slow training with checkpoints)."""
    global STEP_SLEEP
    STEP_SLEEP = 0.15
    torch.set_num_threads(1)
    tiny(workdir=Path(workdir), **RESUME_OPTIONS).fit(TRAIN, VAL)


def test_resume_after_sigkill_ends_equal_to_an_uninterrupted_run(tmp_path, one_thread):
    checkpoint = tmp_path / "tiny-train-checkpoint.pt"
    code = f"import sys; sys.path.insert(0, {str(HERE)!r}); import test_training as t; " \
           f"t.run_in_subprocess({str(tmp_path)!r})"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while not checkpoint.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert checkpoint.exists(), "the subprocess wrote no checkpoint"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    done = torch.load(checkpoint, weights_only=True)["epochs_done"]
    assert 1 <= done < RESUME_OPTIONS["epochs"]

    resumed = tiny(workdir=tmp_path, **RESUME_OPTIONS).fit(TRAIN, VAL)
    assert resumed.resumed_from_epoch == done
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3, 4, 5]
    uninterrupted = tiny(**RESUME_OPTIONS).fit(TRAIN, VAL)
    assert same_params(params(resumed), params(uninterrupted))
    assert resumed.best_epoch == uninterrupted.best_epoch
    assert [h["val_loss"] for h in resumed.history] == [h["val_loss"] for h in uninterrupted.history]


class SignalledAt(TinyModel):
    """Sends its own process `signum` during training step `at` (SIGINT: a user's Ctrl-C)."""

    at, signum = 7, signal.SIGINT

    def train_step(self, inputs, optimizer, phase, grad_clip):
        self.steps_taken = getattr(self, "steps_taken", 0) + 1
        if self.steps_taken == self.at:
            # without a stop handler the signal would end the test process instead of failing the test
            handler = signal.getsignal(self.signum)
            assert type(getattr(handler, "__self__", None)).__name__ == "StopRequest", "no stop handler"
            os.kill(os.getpid(), self.signum)
        return super().train_step(inputs, optimizer, phase, grad_clip)


@pytest.mark.parametrize("at, where", [(7, "at batch 3 of 4 of epoch 2"), (8, "after epoch 2 of 5")])
def test_ctrl_c_stops_an_epoch_part_way_and_resuming_loses_nothing(tmp_path, at, where):
    ctx = FitContext(PROTOCOL, workdir=tmp_path, progress=False, options=dict(RESUME_OPTIONS))
    stopped = type("Stopped", (SignalledAt,), {"at": at})(ctx)
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(Interrupted, match=f"stopped by SIGINT {where}") as caught:
        stopped.fit(TRAIN, VAL)
    assert caught.value.exit_code == 130
    assert signal.getsignal(signal.SIGINT) is before                           # put back
    saved = torch.load(tmp_path / "tiny-train-checkpoint.pt", weights_only=True)
    assert (saved["epochs_done"], (saved["epoch_progress"] or {}).get("batches_done")) == \
        ((1, 3) if at == 7 else (2, None))
    assert saved_progress(tmp_path) == ({"epochs_done": 1, "batches_done": 3} if at == 7 else {"epochs_done": 2})
    resumed = tiny(workdir=tmp_path, **RESUME_OPTIONS).fit(TRAIN, VAL)
    uninterrupted = tiny(**RESUME_OPTIONS).fit(TRAIN, VAL)
    assert same_params(params(resumed), params(uninterrupted))
    for key in ("epoch", "train_loss", "val_loss", "lr", "steps"):
        assert [h[key] for h in resumed.history] == [h[key] for h in uninterrupted.history], key


def test_finished_checkpoint_is_reused_and_a_foreign_one_refused(tmp_path):
    first = tiny(workdir=tmp_path).fit(TRAIN, VAL)
    again = tiny(workdir=tmp_path).fit(TRAIN, VAL)
    assert again.resumed_from_epoch == 3 and same_params(params(first), params(again))
    with pytest.raises(BenchError, match="different run configuration"):
        tiny(workdir=tmp_path, lr="0.5").fit(TRAIN, VAL)



def earlier_fingerprint(model: TorchPredictor, protocol_text: str) -> str:
    """A checkpoint fingerprint as code before the canonical protocol form wrote it: the protocol's
    text in place of `Protocol.to_dict()` (spelled out here, not taken from the module)."""
    import hashlib
    import json

    config = {"model": model.name, "hp": model.settings(), "options": model.context.options,
              "seed": model.context.seed, "fraction": model.context.train_fraction,
              "n_train": len(TRAIN), "n_val": len(VAL), "protocol": protocol_text}
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


@pytest.mark.parametrize("spelling", ["repr", "repr before split_folds existed"])
def test_a_checkpoint_of_earlier_code_resumes_when_only_a_later_protocol_field_was_added(tmp_path, spelling):
    first = tiny(workdir=tmp_path).fit(TRAIN, VAL)
    text = repr(PROTOCOL)
    if spelling != "repr":
        assert ", split_folds=1, split_fold=0" in text
        text = text.replace(", split_folds=1, split_fold=0", "")
    path = tmp_path / "tiny-train-checkpoint.pt"
    blob = torch.load(path, weights_only=True)
    assert blob["fingerprint"] != earlier_fingerprint(first, text)
    blob["fingerprint"] = earlier_fingerprint(first, text)
    torch.save(blob, path)
    again = tiny(workdir=tmp_path).fit(TRAIN, VAL)
    assert again.resumed_from_epoch == 3 and same_params(params(first), params(again))
    other = TinyModel(FitContext(PROTOCOL.replace(split_folds=5, split_fold=1), workdir=tmp_path, progress=False))
    with pytest.raises(BenchError, match="different run configuration"):
        other.fit(TRAIN, VAL)

def test_save_load_round_trip(tmp_path):
    model = tiny().fit(TRAIN, VAL)
    model.save(tmp_path / "tiny.pkl")
    loaded = tiny().load(tmp_path / "tiny.pkl")
    batch = VAL.gather(np.arange(8))
    np.testing.assert_array_equal(model.predict(batch).mu, loaded.predict(batch).mu)
    assert loaded.best_epoch == model.best_epoch
