"""Generic simulated annealing over batches of independent chains (GraspIt's schedule).

Cooling (Ingber): T(k) = T0 exp(-c k^(1/d)), with k starting at the offset K0. A worse neighbour
is accepted with probability exp((E_old - E_new) * energy_scale / T) (energy_scale is GraspIt's
1e-6 adjustment, so the effective energy temperature T / 1e-6 falls from about 9.4 at k = 30 000
to 0.55 at k = 70 000). Each variable moves by y * max_jump, y from Ingber's heavy-tailed
generating distribution at the neighbour temperature; values outside a variable's box are
resampled (never clipped), circular variables wrap. Up to ``max_neighbour_tries`` neighbours are
drawn to find a legal one.

Budget: ``steps`` annealing steps per chain spread evenly over k in [K0, k_end], so a short budget
follows the same temperature range as GraspIt's 70 000-step plan (steps = k_end - K0 reproduces it
exactly). Many chains run together as numpy arrays; the energy and legality callbacks get the states
of the chains that need them with those chains' indices.

:func:`anneal` runs one batch of chains in lock step. :func:`anneal_stream` keeps a fixed number of
slots busy: each slot runs a chain on its own position in the schedule, a finished (or pruned)
chain is handed back and its slot refilled at once, so the batches stay full. Pruning: after a
given fraction of its budget a chain whose best energy is still above a threshold stops early.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ConfigError

__all__ = ["AnnealingConfig", "AnnealingResult", "StreamStats", "temperature", "schedule", "ingber_steps", "anneal",
           "anneal_stream"]

EnergyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
LegalFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class AnnealingConfig:
    """Simulated-annealing parameters (GraspIt defaults where it has them).

    Attributes:
        steps: annealing steps per chain (the budget; GraspIt: 40 000-70 000 after the offset).
            200 by default: on the YCB sugar box, 100 / 200 / 400 steps cost 1356 / 1598 / 2556
            energy evaluations per envelope grasp (407 / 347 / 611 per pinch grasp) with median
            energies 16.5 / 14.6 / 14.1 (pinch 15.4 / 14.1 / 10.5).
        k0: step offset K0 where the schedule starts (GraspIt: 30 000).
        k_end: schedule position of the last step (GraspIt's 70 000-step plan).
        t0: T0 of the cooling schedule (GraspIt: 1e6).
        cooling_c / cooling_dims: c and d of T(k) = T0 exp(-c k^(1/d)) (GraspIt: 7 and 8).
        energy_scale: multiplies energy differences in the acceptance test (GraspIt: 1e-6).
        neighbour_scale: neighbour temperature = T(k) * this (GraspIt's neighbour adjustment;
            unverified, 1 keeps one schedule for both).
        max_neighbour_tries: neighbours drawn per step to find a legal one (GraspIt: about 10).
        max_resample_tries: redraws of an out-of-box variable before it keeps its value.
        record_trace: keep every chain's current energy after every step.
    """

    steps: int = 200
    k0: int = 30_000
    k_end: int = 70_000
    t0: float = 1e6
    cooling_c: float = 7.0
    cooling_dims: float = 8.0
    energy_scale: float = 1e-6
    neighbour_scale: float = 1.0
    max_neighbour_tries: int = 10
    max_resample_tries: int = 20
    record_trace: bool = False

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError(f"AnnealingConfig.steps must be >= 1, got {self.steps}")
        if self.k_end < self.k0 or self.k0 < 1:
            raise ConfigError(f"AnnealingConfig: need 1 <= k0 <= k_end, got k0={self.k0}, k_end={self.k_end}")
        if self.max_neighbour_tries < 1:
            raise ConfigError("AnnealingConfig.max_neighbour_tries must be >= 1")


@dataclass(frozen=True, eq=False)
class AnnealingResult:
    """Outcome of :func:`anneal` for B chains over D variables.

    Attributes:
        best_states: (B, D) lowest-energy state each chain visited.
        best_energies: (B,) their energies.
        final_states / final_energies: (B, D) / (B,) states at the end.
        trace: (steps + 1, B) current energy after every step (row 0: initial), or None.
        accepted: (B,) accepted moves per chain.
        energy_evaluations: energy callback evaluations (states), initial ones included.
        legality_evaluations: legality callback evaluations (states).
        steps: steps run.
    """

    best_states: np.ndarray
    best_energies: np.ndarray
    final_states: np.ndarray
    final_energies: np.ndarray
    trace: np.ndarray | None
    accepted: np.ndarray
    energy_evaluations: int
    legality_evaluations: int
    steps: int


def temperature(k: np.ndarray | float, *, t0: float = 1e6, c: float = 7.0, dims: float = 8.0) -> np.ndarray:
    """Ingber's cooling schedule T(k) = t0 exp(-c k^(1/dims))."""
    return t0 * np.exp(-c * np.power(np.asarray(k, dtype=np.float64), 1.0 / dims))


def schedule(config: AnnealingConfig) -> np.ndarray:
    """(steps,) temperatures of the steps: k spread evenly over [k0, k_end]."""
    if config.steps == 1:
        k = np.array([float(config.k0)])
    else:
        k = np.linspace(config.k0, config.k_end, config.steps)
    return temperature(k, t0=config.t0, c=config.cooling_c, dims=config.cooling_dims)


def ingber_steps(rng: np.random.Generator, t: float, shape) -> np.ndarray:
    """Ingber's generating distribution on [-1, 1] at temperature ``t``:
    u ~ U(0, 1), v = |2u - 1|, y = sign(u - 1/2) t ((1 + 1/t)^v - 1). Heavy-tailed: at small t most
    draws are tiny and a few span the whole range."""
    u = rng.random(shape)
    v = np.abs(2.0 * u - 1.0)
    y = t * np.expm1(v * np.log1p(1.0 / t))
    return np.where(u < 0.5, -y, y)


def _propose(x: np.ndarray, lower: np.ndarray, upper: np.ndarray, max_jump: np.ndarray, circular: np.ndarray,
             t: float | np.ndarray, rng: np.random.Generator, max_tries: int) -> np.ndarray:
    new = x + ingber_steps(rng, t, x.shape) * max_jump
    period = np.where(circular, upper - lower, 1.0)  # non-circular entries may have an empty box
    wrapped = lower + np.mod(new - lower, period)
    new = np.where(circular, wrapped, new)
    bad = ~circular & ((new < lower) | (new > upper))
    for _ in range(max_tries):
        if not bad.any():
            break
        redraw = x + ingber_steps(rng, t, x.shape) * max_jump
        new = np.where(bad, redraw, new)
        bad = ~circular & ((new < lower) | (new > upper))
    return np.where(bad, x, new)


def anneal(energy_fn: EnergyFn, initial_states: np.ndarray, *, lower: np.ndarray, upper: np.ndarray,
           max_jump: np.ndarray, rng: np.random.Generator, config: AnnealingConfig = AnnealingConfig(),
           circular: np.ndarray | None = None, legal_fn: LegalFn | None = None,
           on_step: Callable[[int, np.ndarray], None] | None = None) -> AnnealingResult:
    """Minimise ``energy_fn`` from B initial states by simulated annealing, all chains at once.

    Args:
        energy_fn: ``(states (M, D), chain_index (M,)) -> (M,)`` energies.
        initial_states: (B, D) start states (inside their boxes).
        lower, upper: (D,) or (B, D) box constraints per chain; for circular variables the period.
        max_jump: (D,) largest move per variable (a neighbour moves by y * max_jump, |y| <= 1).
        rng: the random generator (the only source of randomness).
        circular: (D,) bool, variables that wrap around [lower, upper).
        legal_fn: ``(states (M, D), chain_index (M,)) -> (M,) bool``; illegal neighbours are
            redrawn (up to ``config.max_neighbour_tries``), a chain without a legal one stays put.
        on_step: called as ``on_step(step, current_energies)`` after every step (logging).

    Returns:
        :class:`AnnealingResult`.
    """
    x = np.array(initial_states, dtype=np.float64, copy=True)
    if x.ndim != 2:
        raise ConfigError(f"anneal: initial_states must be (B, D), got shape {x.shape}")
    n_chains, n_vars = x.shape
    lower = np.broadcast_to(np.asarray(lower, dtype=np.float64), x.shape)
    upper = np.broadcast_to(np.asarray(upper, dtype=np.float64), x.shape)
    max_jump = np.broadcast_to(np.asarray(max_jump, dtype=np.float64), (n_vars,))
    circ = np.zeros(n_vars, bool) if circular is None else np.asarray(circular, dtype=bool).reshape(n_vars)
    circ = np.broadcast_to(circ, x.shape)
    if np.any(upper < lower):
        raise ConfigError("anneal: some upper bound is below its lower bound")
    all_chains = np.arange(n_chains)
    e = np.asarray(energy_fn(x, all_chains), dtype=np.float64).reshape(n_chains)
    energy_evals, legal_evals = n_chains, 0
    best_x, best_e = x.copy(), e.copy()
    accepted = np.zeros(n_chains, dtype=np.int64)
    temps = schedule(config)
    trace = np.empty((len(temps) + 1, n_chains)) if config.record_trace else None
    if trace is not None:
        trace[0] = e
    for step, t in enumerate(temps):
        t_nbr = t * config.neighbour_scale
        candidate = x.copy()
        found = np.zeros(n_chains, dtype=bool)
        pending = all_chains
        for _ in range(config.max_neighbour_tries):
            proposal = _propose(x[pending], lower[pending], upper[pending], max_jump, circ[pending], t_nbr,
                                rng, config.max_resample_tries)
            if legal_fn is None:
                ok = np.ones(len(pending), dtype=bool)
            else:
                ok = np.asarray(legal_fn(proposal, pending), dtype=bool)
                legal_evals += len(pending)
            candidate[pending[ok]] = proposal[ok]
            found[pending[ok]] = True
            pending = pending[~ok]
            if len(pending) == 0:
                break
        moving = np.flatnonzero(found)
        if len(moving):
            e_new = np.asarray(energy_fn(candidate[moving], moving), dtype=np.float64)
            energy_evals += len(moving)
            delta = e_new - e[moving]
            with np.errstate(over="ignore"):
                p_accept = np.exp(np.minimum(-delta * config.energy_scale / t, 0.0))
            take = (delta < 0) | (rng.random(len(moving)) < p_accept)
            idx = moving[take]
            x[idx] = candidate[idx]
            e[idx] = e_new[take]
            accepted[idx] += 1
            better = idx[e[idx] < best_e[idx]]
            best_x[better] = x[better]
            best_e[better] = e[better]
        if trace is not None:
            trace[step + 1] = e
        if on_step is not None:
            on_step(step, e)
    return AnnealingResult(best_states=best_x, best_energies=best_e, final_states=x, final_energies=e,
                           trace=trace, accepted=accepted, energy_evaluations=energy_evals,
                           legality_evaluations=legal_evals, steps=len(temps))


@dataclass(frozen=True)
class StreamStats:
    """Counts of one :func:`anneal_stream` run.

    Attributes:
        chains: chains started; pruned: chains stopped early by a prune rule.
        steps: annealing steps run over all chains.
        energy_evaluations / legality_evaluations: callback evaluations (states).
        stopped: the ``finish`` callback asked to stop.
    """

    chains: int
    pruned: int
    steps: int
    energy_evaluations: int
    legality_evaluations: int
    stopped: bool


RefillFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
FinishFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], bool]


def anneal_stream(energy_fn: EnergyFn, refill: RefillFn, finish: FinishFn, *, slots: int, n_vars: int,
                  max_jump: np.ndarray, rng: np.random.Generator, config: AnnealingConfig = AnnealingConfig(),
                  circular: np.ndarray | None = None, legal_fn: LegalFn | None = None,
                  prune: tuple[tuple[float, float], ...] = ()) -> StreamStats:
    """Simulated annealing of a stream of chains over ``slots`` slots kept busy (same moves and
    acceptance as :func:`anneal`; each chain follows the whole schedule unless pruned).

    Args:
        energy_fn / legal_fn: as in :func:`anneal`, called with slot indices as the chain index.
        refill: ``refill(free_slots (F,)) -> (initial (n, D), lower (n, D), upper (n, D))`` with
            n <= F new chains for the first n free slots (n = 0: none now; the stream ends when no
            chain runs and refill gives none).
        finish: ``finish(slots (K,), best_states (K, D), best_energies (K,), traces (K, steps + 1),
            pruned (K,) bool) -> stop`` for chains that completed or were pruned, before their slots
            are refilled (traces hold NaN after a pruned chain's last step). True stops the stream.
        slots: chains run at once. n_vars: D.
        prune: ``(fraction, threshold)`` rules: after ``ceil(fraction * steps)`` steps a chain whose
            best energy is above ``threshold`` stops.
        max_jump / rng / config / circular: as in :func:`anneal`.

    Returns:
        :class:`StreamStats`.
    """
    if slots < 1:
        raise ConfigError(f"anneal_stream: slots must be >= 1, got {slots}")
    temps = schedule(config) * config.neighbour_scale
    acc_temps = schedule(config)
    n_steps = len(temps)
    rules = [(min(n_steps, max(1, int(math.ceil(f * n_steps)))), float(thr)) for f, thr in prune]
    max_jump = np.broadcast_to(np.asarray(max_jump, dtype=np.float64), (n_vars,))
    circ_row = np.zeros(n_vars, bool) if circular is None else np.asarray(circular, dtype=bool).reshape(n_vars)
    x = np.zeros((slots, n_vars))
    lower = np.zeros((slots, n_vars))
    upper = np.zeros((slots, n_vars))
    e = np.zeros(slots)
    best_x = np.zeros((slots, n_vars))
    best_e = np.zeros(slots)
    k = np.zeros(slots, dtype=np.int64)
    active = np.zeros(slots, dtype=bool)
    trace = np.full((slots, n_steps + 1), np.nan)
    counts = dict(chains=0, pruned=0, steps=0, energy=0, legal=0)

    def fill(free: np.ndarray) -> None:
        if len(free) == 0:
            return
        init, lo, hi = refill(free)
        n = len(init)
        if n == 0:
            return
        if n > len(free):
            raise ConfigError(f"anneal_stream: refill returned {n} chains for {len(free)} free slots")
        s = free[:n]
        lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), (n, n_vars))
        hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), (n, n_vars))
        if np.any(hi < lo):
            raise ConfigError("anneal_stream: some upper bound is below its lower bound")
        x[s], lower[s], upper[s] = init, lo, hi
        e[s] = np.asarray(energy_fn(x[s], s), dtype=np.float64).reshape(n)
        counts["energy"] += n
        best_x[s], best_e[s] = x[s], e[s]
        k[s] = 0
        trace[s] = np.nan
        trace[s, 0] = e[s]
        active[s] = True
        counts["chains"] += n

    fill(np.arange(slots))
    stopped = False
    while active.any() and not stopped:
        idx = np.flatnonzero(active)
        t_rows = temps[k[idx]][:, None]
        circ = np.broadcast_to(circ_row, (len(idx), n_vars))
        candidate = x[idx].copy()
        found = np.zeros(len(idx), dtype=bool)
        pending = np.arange(len(idx))
        for _ in range(config.max_neighbour_tries):
            rows = idx[pending]
            proposal = _propose(x[rows], lower[rows], upper[rows], max_jump, circ[pending], t_rows[pending],
                                rng, config.max_resample_tries)
            if legal_fn is None:
                ok = np.ones(len(pending), dtype=bool)
            else:
                ok = np.asarray(legal_fn(proposal, rows), dtype=bool)
                counts["legal"] += len(pending)
            candidate[pending[ok]] = proposal[ok]
            found[pending[ok]] = True
            pending = pending[~ok]
            if len(pending) == 0:
                break
        moving = np.flatnonzero(found)
        if len(moving):
            rows = idx[moving]
            e_new = np.asarray(energy_fn(candidate[moving], rows), dtype=np.float64)
            counts["energy"] += len(moving)
            delta = e_new - e[rows]
            with np.errstate(over="ignore"):
                p_accept = np.exp(np.minimum(-delta * config.energy_scale / acc_temps[k[rows]], 0.0))
            take = (delta < 0) | (rng.random(len(moving)) < p_accept)
            r = rows[take]
            x[r] = candidate[moving[take]]
            e[r] = e_new[take]
            better = r[e[r] < best_e[r]]
            best_x[better] = x[better]
            best_e[better] = e[better]
        k[idx] += 1
        counts["steps"] += len(idx)
        trace[idx, k[idx]] = e[idx]
        done = k[idx] >= n_steps
        pruned = np.zeros(len(idx), dtype=bool)
        for at, threshold in rules:
            pruned |= (k[idx] == at) & (best_e[idx] > threshold) & ~done
        finished = done | pruned
        if finished.any():
            s = idx[finished]
            counts["pruned"] += int(pruned.sum())
            active[s] = False
            stopped = bool(finish(s, best_x[s].copy(), best_e[s].copy(), trace[s].copy(), pruned[finished]))
            if not stopped:
                fill(s)
        if not active.any() and not stopped:
            fill(np.arange(slots))
    return StreamStats(chains=counts["chains"], pruned=counts["pruned"], steps=counts["steps"],
                       energy_evaluations=counts["energy"], legality_evaluations=counts["legal"], stopped=stopped)
