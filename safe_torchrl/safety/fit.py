"""Fitting the constraint model on D (the paper's Eq. (2)), and how good the fit is."""
from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass

import torch
from tqdm import tqdm
from torch import Tensor

from safe_torchrl.constraints import CollisionAvoidance
from safe_torchrl.errors import SafeTorchRLError
from safe_torchrl.safety.data import Transitions
from safe_torchrl.safety.model import ConstraintModel
from safe_torchrl.obstacles import StaticConstraint
from safe_torchrl.safety.pairwise import PairwiseConstraintModel
from safe_torchrl.safety.static_model import StaticConstraintModel, StaticFrames
from safe_torchrl.seeding import rng_preserved

log = logging.getLogger(__name__)


class FitDiverged(SafeTorchRLError, ValueError):
    """The fit's loss became non-finite: the learning rate is too large or the data is extreme."""


@dataclass
class FitReport:
    """Validation quality of a fitted model.

    ``val_mse``: mean over constraints of Eq. (2)'s mean squared error.
    ``val_within_tol``: share of (transition, constraint) pairs whose next signal
    is predicted within ``tol``. ``hold_within_tol``: the same share for the
    naive prediction c(x') = c(x), for scale.
    """

    train_mse: float
    val_mse: float
    val_mse_per_constraint: list[float]
    val_within_tol: float
    hold_within_tol: float
    tol: float
    num_train: int
    num_val: int
    epochs: int  # epochs run (fewer than asked when early stopping ended the fit)
    best_epoch: int | None = None  # the epoch (1-based) whose weights were kept, with early stopping

    def as_dict(self) -> dict:
        return asdict(self)


MODEL_KINDS = ("per_pair", "pairwise", "static")


STATIC_CHUNK = 16384  # transitions per pass over the static segments ([chunk, N, M, 2] tensors)


def _static_chunks(data: Transitions, constraint: StaticConstraint, fn):
    """``fn(state, next_state, segments, rows)`` over ``data`` in chunks (``rows``: the constraint's
    at the state), each output concatenated."""
    parts = []
    for start in range(0, len(data), STATIC_CHUNK):
        part = slice(start, start + STATIC_CHUNK)
        state, segments = data.agent_state[part], None if data.segments is None else data.segments[part]
        parts.append(fn(state, data.next_agent_state[part], segments, constraint.rows(state, segments)))
    return [torch.cat(x) for x in zip(*parts)]


def _signals(data: Transitions, constraint) -> tuple[Tensor, Tensor]:
    """c(x) and c(x') [M, K] (static rows: the rows chosen at x, at both)."""
    if isinstance(constraint, StaticConstraint):
        if data.signals is not None:
            return data.signals
        return tuple(_static_chunks(data, constraint, lambda s, s_next, seg, rows: (
            constraint.signal(s, seg, rows), constraint.signal(s_next, seg, rows))))
    return constraint.signal(data.agent_state), constraint.signal(data.next_agent_state)


def _take(x: Tensor, index) -> Tensor:
    """Rows ``index`` of ``x`` (a slice, or an index tensor: ``index_select``, ~4x faster on the CPU
    than advanced indexing for a random batch)."""
    return x.index_select(0, index) if torch.is_tensor(index) else x[index]


def _predict(model, data: Transitions, index, signal: Tensor, constraint) -> Tensor:
    """The model's next signal for transitions ``index`` (the constraint's rows, if it has any). A
    per-pair model reads the joint observation; the shared models and the rows, the world's state."""
    state, action = _take(data.agent_state, index), _take(data.action, index)
    if model.kind == "static":
        if data.frames is not None:
            return model.predict(data.frames.take(index), signal, action)
        segments = None if data.segments is None else _take(data.segments, index)
        return model.predict(model.frames(constraint, state, segments, constraint.rows(state, segments)), signal,
                             action)
    rows = constraint.rows(state) if hasattr(constraint, "rows") else None
    model_input = data.agent_view(_take(data.state, index)) if model.kind == "per_pair" else state
    return model.predict(model_input, signal, action, rows)


def _errors(model, data: Transitions, constraint, batch_size: int):
    """The prediction errors c(x') - predicted [chunk, K] over ``data``, chunk by chunk (no grad);
    returns (the chunks, signal, next signal)."""
    signal, next_signal = _signals(data, constraint)
    with torch.no_grad():
        chunks = [next_signal[sl] - _predict(model, data, sl, signal[sl], constraint)
                  for sl in (slice(start, start + batch_size) for start in range(0, len(data), batch_size))]
    return chunks, signal, next_signal


@torch.no_grad()
def evaluate(model: ConstraintModel, data: Transitions, constraint: CollisionAvoidance, tol: float = 0.01,
             batch_size: int = 65536) -> tuple[Tensor, float, float]:
    """(per-constraint MSE [K], share within tol, share within tol of c(x') = c(x))."""
    chunks, signal, next_signal = _errors(model, data, constraint, batch_size)
    sq_err, within = torch.cat([e.pow(2) for e in chunks]), torch.cat([e.abs() < tol for e in chunks])
    hold = ((next_signal - signal).abs() < tol).float().mean().item()
    return sq_err.mean(0), within.float().mean().item(), hold


def fit_constraint_model(
    data: Transitions,
    constraint: CollisionAvoidance,
    *,
    kind: str = "per_pair",
    hidden: int = 10,
    drift: bool = False,
    lr: float = 5e-4,
    batch_size: int = 256,
    epochs: int = 100,
    val_fraction: float = 0.1,
    tol: float = 0.01,
    seed: int = 0,
    threads: int | None = 1,
    progress: bool = True,
    patience: int | None = None,
) -> tuple[ConstraintModel, FitReport]:
    """Fit the constraint model with Adam on Eq. (2) (paper values as defaults) and report the
    validation error.

    ``kind``: ``"per_pair"``, one sensitivity network per constraint (the paper's;
    :class:`~safe_torchrl.safety.model.ConstraintModel`), or ``"pairwise"``, one shared
    network for every pair of a :class:`~safe_torchrl.constraints.CollisionAvoidance`
    (:class:`~safe_torchrl.safety.pairwise.PairwiseConstraintModel`, ``hidden`` its width),
    which serves any team size.

    The fit draws only from its own streams (``seed``) and leaves every global
    random stream as it found it (:func:`safe_torchrl.seeding.rng_preserved`).

    ``threads``: torch threads during the fit, restored after (``None``: leave torch's
    setting). Its batches are small (256 x K networks), where one thread is fastest, and on a
    machine with another busy process torch's default of one thread per core made an epoch
    ~24x slower (16.8 vs 0.7 s, docs/NOTES.md). ``progress``: a tqdm bar over the epochs with
    the training loss.
    """
    if kind not in MODEL_KINDS:
        raise ValueError(f"fit_constraint_model: kind={kind!r}; choose one of {MODEL_KINDS}.")
    if (kind == "static") != isinstance(constraint, StaticConstraint):
        raise ValueError(f"fit_constraint_model: kind={kind!r} with a {type(constraint).__name__}; the rows between "
                         f"agents and static segments (StaticConstraint) take kind='static', and only they do.")
    if kind == "pairwise" and not hasattr(constraint, "rows"):
        raise ValueError("fit_constraint_model: kind='pairwise' needs pair constraints (CollisionAvoidance); "
                         f"{type(constraint).__name__} has no pairs. Use kind='per_pair'.")
    if not 0 <= val_fraction < 1:
        raise ValueError(f"fit_constraint_model: val_fraction={val_fraction}; it must be in [0, 1).")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"fit_constraint_model: epochs={epochs} and batch_size={batch_size} must be >= 1.")
    if patience is not None and (patience < 1 or val_fraction == 0):
        raise ValueError(f"fit_constraint_model: patience={patience} with val_fraction={val_fraction}; early "
                         "stopping needs patience >= 1 and a validation share (val_fraction > 0), or patience=None.")
    if threads is not None and threads < 1:
        raise ValueError(f"fit_constraint_model: threads={threads}; use >= 1, or None for torch's setting.")
    for name in ("state", "action", "next_state", "agent_state", "next_agent_state"):
        if getattr(data, name) is None:
            continue
        bad = (~torch.isfinite(getattr(data, name))).sum().item()
        if bad:
            raise ValueError(f"fit_constraint_model: data.{name} has {bad} non-finite values; the fit needs finite "
                             "transitions (check the env settings that produced them, e.g. env.u_multiplier).")
    n_val = data.validation_size(val_fraction)
    if n_val >= len(data):
        raise ValueError(f"fit_constraint_model: val_fraction={val_fraction} of {len(data)} transitions leaves none "
                         "to train on; lower val_fraction or collect more data.")
    before = torch.get_num_threads()
    try:
        if threads is not None:
            torch.set_num_threads(threads)
        with rng_preserved():
            torch.manual_seed(seed)
            return _fit(data, constraint, kind=kind, hidden=hidden, drift=drift, lr=lr, batch_size=batch_size, epochs=epochs,
                        val_fraction=val_fraction, tol=tol, generator=torch.Generator().manual_seed(seed),
                        progress=progress, patience=patience)
    finally:
        torch.set_num_threads(before)


def _check_loss(which: str, loss: float, epoch: int, lr: float) -> None:
    if not math.isfinite(loss):
        raise FitDiverged(f"the constraint model's fit diverged at epoch {epoch}: {which} loss {loss}. Lower the "
                          f"learning rate (lr={lr:g}, safety.model.lr; the paper's is 5e-4) or check the data's "
                          "env settings (e.g. env.u_multiplier).")


def _val_loss(model, val: Transitions, constraint, batch_size: int = 65536) -> float:
    """Eq. (2)'s loss on ``val`` (sum over constraints of the mean squared error)."""
    total = torch.zeros(())
    for err in _errors(model, val, constraint, batch_size)[0]:
        total = total + err.pow(2).sum(0).sum()
    return total.item() / len(val)


def _fit(data, constraint, *, kind, hidden, drift, lr, batch_size, epochs, val_fraction, tol, generator, progress,
         patience=None):
    train, val = data.split(val_fraction, generator)
    signal, next_signal = _signals(train, constraint)
    if kind == "static":
        model = StaticConstraintModel(hidden=hidden, drift=drift)
        for part in (p for p in (train, val) if len(p)):  # the rows' frames depend on the data only: computed once
            part.frames = StaticFrames(*_static_chunks(part, constraint, lambda s, s_next, seg, rows: tuple(
                model.frames(constraint, s, seg, rows))))
            part.signals = (signal, next_signal) if part is train else _signals(part, constraint)
        model.set_normalization(train.frames, signal, next_signal)
    elif kind == "pairwise":
        model = PairwiseConstraintModel(hidden=hidden, drift=drift)
        model.set_normalization(train.agent_state, signal, next_signal)
    else:
        model = ConstraintModel(data.state.shape[1], data.action.shape[1], constraint.num_constraints,
                                hidden=hidden, drift=drift)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    bar = tqdm(range(epochs), desc="constraint model fit", unit="epoch", disable=not progress)
    best, best_epoch, best_state, run = float("inf"), None, None, 0
    for epoch in bar:
        perm = torch.randperm(len(train), generator=generator)
        total = torch.zeros((), dtype=torch.float64)
        for start in range(0, len(train), batch_size):
            idx = perm[start : start + batch_size]
            loss = (_take(next_signal, idx) - _predict(model, train, idx, _take(signal, idx), constraint)
                    ).pow(2).mean(0).sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += loss.detach() * len(idx)  # no host read per batch
        run = epoch + 1
        train_loss = total.item() / len(train)
        _check_loss("training", train_loss, run, lr)
        postfix = {"train_loss": f"{train_loss:.3e}"}
        stop = False
        if patience is not None:
            val_loss = _val_loss(model, val, constraint)
            _check_loss("validation", val_loss, run, lr)
            postfix["val_loss"] = f"{val_loss:.3e}"
            if val_loss < best:
                best, best_epoch = val_loss, run
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            stop = run - best_epoch >= patience
        bar.set_postfix(postfix)
        if epoch % 10 == 0 or epoch == epochs - 1 or stop:
            log.info("constraint model epoch %d/%d: %s", run, epochs,
                     ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in postfix.items()))
        if stop:
            log.info("constraint model: early stop after epoch %d, keeping epoch %d (val loss %.3e)",
                     run, best_epoch, best)
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.requires_grad_(False)
    train_mse = evaluate(model, train, constraint, tol)[0].mean().item()
    eval_set = val if len(val) else train
    per_constraint, within, hold = evaluate(model, eval_set, constraint, tol)
    report = FitReport(train_mse, per_constraint.mean().item(), per_constraint.tolist(), within, hold, tol,
                       len(train), len(val), run, best_epoch)
    return model, report
