"""The constraint model: the fit recovers known sensitivities, drift, save/load, the cache."""
from __future__ import annotations

import pytest
import torch

from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.safety.data import Transitions
from safe_torchrl.safety.fit import evaluate, fit_constraint_model
from safe_torchrl.safety.model import ConstraintModel
from safe_torchrl.safety.store import (cached_constraint_model, load_constraint_model, model_from_config,
                                       save_constraint_model)

N = 3
PAIRS = [(i, j) for i in range(N) for j in range(N) if i != j]  # the documented row-major order


def _collinear_transitions(m: int, B: torch.Tensor, drift: torch.Tensor, seed: int = 0) -> Transitions:
    """Agents on a common horizontal line, in the order x_0 < x_1 < x_2 with gaps >= 0.6; the
    action moves agent i along x by B[i] @ a (+ drift[i]), never more than 0.1, so the order
    is kept and every distance changes exactly linearly:
    d_ij(x') - d_ij(x) = sign(x_i - x_j) * ((B[i] - B[j]) @ a + drift[i] - drift[j]).
    Observation per agent: its position (2 values)."""
    g = torch.Generator().manual_seed(seed)
    x0 = 2 * torch.rand(m, generator=g) - 1
    gaps = 0.6 + 0.6 * torch.rand(m, N - 1, generator=g)
    x = torch.cat([x0[:, None], x0[:, None] + gaps.cumsum(-1)], -1)  # [m, N]
    y = (2 * torch.rand(m, 1, generator=g) - 1).expand(m, N)
    action = 2 * torch.rand(m, 2 * N, generator=g) - 1
    x_next = x + action @ B.T + drift
    state = torch.stack([x, y], -1).reshape(m, 2 * N)
    next_state = torch.stack([x_next, y], -1).reshape(m, 2 * N)
    return Transitions(state, action, next_state, n_agents=N)


def _analytic(B: torch.Tensor, drift: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The exact g_j and h_j of c_j = -d_ij for the collinear data (x_i < x_j iff i < j)."""
    g, h = [], []
    for i, j in PAIRS:
        s = 1.0 if i > j else -1.0  # sign(x_i - x_j)
        g.append(-s * (B[i] - B[j]))
        h.append(-s * (drift[i] - drift[j]))
    return torch.stack(g), torch.stack(h)


def _rms(x: torch.Tensor) -> float:
    return x.pow(2).mean().sqrt().item()


def _sensitivity():
    g = torch.Generator().manual_seed(7)
    return 0.03 * (2 * torch.rand(N, 2 * N, generator=g) - 1)  # |B a| <= 0.09


def test_fit_recovers_a_known_linear_sensitivity():
    B = _sensitivity()
    data = _collinear_transitions(6000, B, torch.zeros(N))
    constraint = CollisionAvoidance(N, 0.33)
    model, report = fit_constraint_model(data, constraint, epochs=25, lr=1e-2, batch_size=128, seed=0)
    g_true, _ = _analytic(B, torch.zeros(N))
    fresh = _collinear_transitions(1000, B, torch.zeros(N), seed=5)  # states the fit has not seen
    g_fit, drift = model(fresh.state)
    assert torch.all(drift == 0)
    err = _rms(g_fit - g_true)
    assert err < 2e-3, err  # entries of g are up to 0.06 in size, RMS about 0.03
    # the check can fail: half the sensitivity is far away
    assert _rms(g_fit - _analytic(0.5 * B, torch.zeros(N))[0]) > 5e-3
    assert report.val_mse < 1e-5  # the change in c has variance ~1e-3
    assert report.val_within_tol > 0.99
    assert report.hold_within_tol < 0.5  # c(x') = c(x) is not good enough here
    assert report.num_val == 600 and report.num_train == 5400
    assert len(report.val_mse_per_constraint) == 6


def test_drift_fits_an_action_independent_term():
    B = _sensitivity()
    drift_true = torch.tensor([0.03, -0.02, 0.01])
    data = _collinear_transitions(6000, B, drift_true)
    constraint = CollisionAvoidance(N, 0.33)
    g_true, h_true = _analytic(B, drift_true)
    with_drift, rep_drift = fit_constraint_model(data, constraint, drift=True, epochs=25, lr=1e-2,
                                                 batch_size=128, seed=0)
    without, rep_plain = fit_constraint_model(data, constraint, drift=False, epochs=25, lr=1e-2,
                                              batch_size=128, seed=0)
    fresh = _collinear_transitions(1000, B, drift_true, seed=5)
    g_fit, h_fit = with_drift(fresh.state)
    assert _rms(h_fit - h_true) < 2e-3  # h entries are 0.02 to 0.05
    assert _rms(g_fit - g_true) < 2e-3
    assert rep_drift.val_mse < 1e-5
    # g(x)^T a with mean-zero actions cannot produce a constant: the error stays about h^2
    floor = (h_true**2).mean().item()
    assert rep_plain.val_mse > 0.5 * floor > 100 * rep_drift.val_mse
    # linearized constraints: G a <= h from c(x) + h(x) + g(x)^T a <= C
    signal = constraint.signal(fresh.agent_view(fresh.state))
    G, h = with_drift.linearized_constraints(fresh.state, signal, constraint.bound)
    torch.testing.assert_close(G, g_fit)
    torch.testing.assert_close(h, constraint.bound - signal - h_fit)


def test_evaluate_matches_a_direct_computation():
    model = ConstraintModel(6, 6, 6, drift=True)
    data = _collinear_transitions(300, _sensitivity(), torch.zeros(N))
    constraint = CollisionAvoidance(N, 0.33)
    mse, within, hold = evaluate(model, data, constraint, tol=0.01, batch_size=64)
    pos = data.agent_view(data.state)
    nxt = data.agent_view(data.next_state)
    d = torch.stack([torch.linalg.vector_norm(pos[:, i] - pos[:, j], dim=-1) for i, j in PAIRS], -1)
    dn = torch.stack([torch.linalg.vector_norm(nxt[:, i] - nxt[:, j], dim=-1) for i, j in PAIRS], -1)
    with torch.no_grad():
        g, h = model(data.state)
        pred = -d + h + torch.einsum("bkn,bn->bk", g, data.action)
    torch.testing.assert_close(mse, (-dn - pred).pow(2).mean(0))
    assert within == pytest.approx(((-dn - pred).abs() < 0.01).float().mean().item())
    assert hold == pytest.approx(((dn - d).abs() < 0.01).float().mean().item())


def test_save_load_round_trip(tmp_path, fitted_model):
    model, report = fitted_model
    config = {"env": {"n_agents": 3}, "model": model.config(), "epochs": 5}
    path = tmp_path / "m.pt"
    save_constraint_model(path, model, config, report)
    loaded, stored, loaded_report = load_constraint_model(path, expected_config=config)
    assert stored == config
    assert loaded_report == report
    assert loaded.config() == model.config()
    x = torch.randn(7, model.state_dim)
    for a, b in zip(model(x), loaded(x)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not any(p.requires_grad for p in loaded.parameters())


def test_load_with_another_config_raises(tmp_path, fitted_model):
    model, report = fitted_model
    path = tmp_path / "m.pt"
    save_constraint_model(path, model, {"epochs": 5}, report)
    with pytest.raises(ValueError, match="another config"):
        load_constraint_model(path, expected_config={"epochs": 6})


def test_cache_reuses_and_refits_on_a_changed_config(tmp_path, random_transitions, constraint):
    calls = []

    def fit(epochs):
        def run():
            calls.append(epochs)
            return fit_constraint_model(random_transitions, constraint, epochs=epochs, lr=3e-3, seed=0)
        return run

    config = {"env": {"n_agents": 3, "init": "safe"}, "epochs": 1}
    m1, r1, p1, reused1 = cached_constraint_model(config, tmp_path, fit(1))
    assert (reused1, calls) == (False, [1])
    m2, r2, p2, reused2 = cached_constraint_model(dict(config), tmp_path, fit(1))
    assert (reused2, calls) == (True, [1])  # no second fit
    assert p2 == p1 and r2 == r1
    x = random_transitions.state[:5]
    torch.testing.assert_close(m1(x)[0], m2(x)[0], rtol=0, atol=0)
    changed = {"env": {"n_agents": 3, "init": "unsafe"}, "epochs": 1}
    _, _, p3, reused3 = cached_constraint_model(changed, tmp_path, fit(2))
    assert (reused3, calls) == (False, [1, 2])
    assert p3 != p1
    # and the original one is still there, untouched
    assert cached_constraint_model(config, tmp_path, fit(3))[3] is True
    assert calls == [1, 2]


def _cache_file(tmp_path):
    return next(p for p in tmp_path.glob("constraint_model-*.pt"))


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "nan_weights"])
def test_a_damaged_cache_file_is_moved_aside_and_refitted(tmp_path, random_transitions, constraint, damage,
                                                         caplog):
    calls = []

    def fit():
        calls.append(1)
        return fit_constraint_model(random_transitions, constraint, epochs=1, lr=3e-3, seed=0)

    config = {"epochs": 1}
    model, _, path, _ = cached_constraint_model(config, tmp_path, fit)
    blob = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(blob[: len(blob) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a torch file" * 10)
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        bad = model_from_config(model.config())
        with torch.no_grad():
            bad.w1.fill_(float("nan"))
        payload = torch.load(path, weights_only=True)
        save_constraint_model(path, bad, payload["config"], None)
    with caplog.at_level("WARNING"):
        again, _, path2, reused = cached_constraint_model(config, tmp_path, fit)
    assert (reused, len(calls)) == (False, 2)  # refitted under the lock
    assert path2 == path and str(path) in caplog.text
    assert "weights_only" not in caplog.text
    assert len(list(tmp_path.glob("*.damaged-*"))) == 1  # kept aside for inspection
    assert all(torch.isfinite(p).all() for p in again.parameters())
    assert cached_constraint_model(config, tmp_path, fit)[3] is True  # the refit is reused


def test_a_non_finite_fit_is_refused(tmp_path, random_transitions, constraint):
    def fit():
        model, report = fit_constraint_model(random_transitions, constraint, epochs=1, lr=3e-3, seed=0)
        with torch.no_grad():
            model.b2.fill_(float("inf"))
        return model, report

    with pytest.raises(ValueError, match="non-finite"):
        cached_constraint_model({"epochs": 1}, tmp_path, fit)
    assert not list(tmp_path.glob("constraint_model-*.pt"))  # nothing cached


def test_the_cache_key_holds_the_format_and_library_versions(tmp_path, random_transitions, constraint,
                                                             monkeypatch):
    from safe_torchrl.safety import store

    def fit():
        return fit_constraint_model(random_transitions, constraint, epochs=1, lr=3e-3, seed=0)

    _, _, path, _ = cached_constraint_model({"epochs": 1}, tmp_path, fit)
    entry = torch.load(path, weights_only=True)["config"]
    assert entry["format"] == store.FORMAT_VERSION and entry["versions"]["torch"] == torch.__version__
    assert set(entry["versions"]) == set(store.FIT_DEPENDENCIES) and entry["code"] == store.code_digest()
    monkeypatch.setattr(store, "dependency_versions", lambda: {**entry["versions"], "vmas": "0.0.1"})
    _, _, other, reused = cached_constraint_model({"epochs": 1}, tmp_path, fit)
    assert other != path and not reused  # another library version never reuses the model
    monkeypatch.setattr(store, "FORMAT_VERSION", store.FORMAT_VERSION + 1)
    assert cached_constraint_model({"epochs": 1}, tmp_path, fit)[2] not in (path, other)


def test_collect_random_transitions_reads_any_vmas_env_by_key():
    """On VMAS's own scenario (no executed_action info) the action is read from the env's action
    key; a key the rollout does not have is refused by name."""
    from torchrl.envs.libs.vmas import VmasEnv

    from safe_torchrl.safety.data import collect_random_transitions

    env = VmasEnv("balance", num_envs=4, n_agents=3, continuous_actions=True, seed=0)
    data = collect_random_transitions(env, num_episodes=4, steps_per_episode=5, action_key=("agents", "action"))
    assert len(data) == 20 and data.n_agents == 3 and data.action.shape == (20, 6)
    assert data.action.abs().max() > 0
    with pytest.raises(ValueError, match="action_key=\\('agents', 'executed_action'\\)") as error:
        collect_random_transitions(env, 4, 5, action_key=("agents", "executed_action"))
    assert "pass its action key, action_key=('agents', 'action')" in str(error.value)  # the fix, named


def test_early_stopping_keeps_the_best_epoch_and_stops_after_patience(monkeypatch):
    """With ``patience`` the fit evaluates the validation loss after every epoch, stops once it has
    not improved for ``patience`` epochs and returns the best epoch's weights; without it, every
    epoch runs and the last weights are kept."""
    import safe_torchrl.safety.fit as fit

    B = _sensitivity()
    data = _collinear_transitions(3000, B, torch.zeros(N))
    constraint = CollisionAvoidance(N, 0.33)
    losses = []
    real = fit._val_loss

    def recorded(model, val, c):
        losses.append(real(model, val, c))
        return losses[-1]

    monkeypatch.setattr(fit, "_val_loss", recorded)
    # A learning rate this large makes the validation loss wander: the best epoch is not the last.
    model, report = fit_constraint_model(data, constraint, epochs=60, lr=0.3, batch_size=64, seed=0, patience=3)
    best = min(range(len(losses)), key=losses.__getitem__)
    assert report.best_epoch == best + 1 and report.epochs == len(losses)
    assert report.epochs == 60 or report.epochs - report.best_epoch == 3
    assert real(model, data.split(0.1, torch.Generator().manual_seed(0))[1], constraint) == pytest.approx(losses[best])
    _, full = fit_constraint_model(data, constraint, epochs=4, lr=1e-2, batch_size=128, seed=0)
    assert full.epochs == 4 and full.best_epoch is None


@pytest.mark.parametrize("patience, val_fraction", [(0, 0.1), (3, 0.0)])
def test_early_stopping_needs_patience_and_a_validation_share(patience, val_fraction):
    data = _collinear_transitions(200, _sensitivity(), torch.zeros(N))
    with pytest.raises(ValueError, match="patience"):
        fit_constraint_model(data, CollisionAvoidance(N, 0.33), epochs=2, patience=patience, val_fraction=val_fraction)
