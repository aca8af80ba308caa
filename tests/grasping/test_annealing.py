"""The simulated-annealing solver: GraspIt's schedule, Ingber neighbours, boxes, known optima."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet.grasping.annealing import AnnealingConfig, anneal, ingber_steps, schedule, temperature


def test_schedule_matches_graspit_numbers():
    # NOTES.md: T/1e-6 starts near 9.4 at k = 30 000 and is 0.55 at k = 70 000.
    assert temperature(30_000) / 1e-6 == pytest.approx(9.4, abs=0.1)
    assert temperature(70_000) / 1e-6 == pytest.approx(0.55, abs=0.01)
    temps = schedule(AnnealingConfig(steps=50))
    assert temps[0] == pytest.approx(temperature(30_000)) and temps[-1] == pytest.approx(temperature(70_000))
    assert np.all(np.diff(temps) < 0)


def test_ingber_steps_are_symmetric_heavy_tailed_and_bounded():
    rng = np.random.default_rng(3)
    t = 1e-5
    y = ingber_steps(rng, t, (200_000,))
    assert np.abs(y).max() <= 1.0
    # Symmetric: half negative within binomial noise (4 sigma of 200k draws ~ 0.0045).
    assert abs((y < 0).mean() - 0.5) < 0.005
    # Analytic tail: P(|y| > a) = 1 - log(1 + a/t) / log(1 + 1/t).
    for a in (1e-3, 1e-2, 1e-1):
        expected = 1 - math.log1p(a / t) / math.log1p(1 / t)
        assert (np.abs(y) > a).mean() == pytest.approx(expected, abs=0.005)


#: Bowl curvature: the schedule's final effective temperature is 0.55 energy units, so a bowl
#: must rise by several units within the tolerance radius for annealing to settle inside it.
BOWL_SCALE = 1e4
#: Distance to the known optimum accepted (a bowl value of 1e4 * 0.02^2 = 4 >> 0.55).
OPTIMUM_TOLERANCE = 0.02


def _bowl(centre):
    def energy(states, chains):
        return BOWL_SCALE * ((states - centre[chains]) ** 2).sum(axis=1)
    return energy


def test_solver_finds_the_minimum_of_a_bowl_and_respects_boxes():
    rng = np.random.default_rng(0)
    n_chains, dims = 64, 4
    lower, upper = np.full(dims, -1.0), np.full(dims, 1.0)
    centre = rng.uniform(-0.8, 0.8, (n_chains, dims))
    start = rng.uniform(-1, 1, (n_chains, dims))
    result = anneal(_bowl(centre), start, lower=lower, upper=upper, max_jump=np.full(dims, 0.5), rng=rng,
                    config=AnnealingConfig(steps=600, record_trace=True))
    assert np.all(np.linalg.norm(result.best_states - centre, axis=1) < OPTIMUM_TOLERANCE)
    assert np.all(result.best_energies <= result.trace.min(axis=0) + 1e-12)
    for states in (result.best_states, result.final_states):
        assert np.all((states >= lower) & (states <= upper))
    assert result.trace.shape == (601, n_chains)


def test_box_constraints_hold_when_the_optimum_is_outside_the_box():
    rng = np.random.default_rng(1)
    n_chains = 32
    centre = np.tile([2.0, -3.0], (n_chains, 1))  # outside: the best is the corner (1, -1)
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    visited = []

    def energy(states, chains):
        visited.append(states.copy())
        return _bowl(centre)(states, chains)

    result = anneal(energy, np.zeros((n_chains, 2)), lower=lower, upper=upper, max_jump=np.array([1.0, 1.0]),
                    rng=rng, config=AnnealingConfig(steps=300))
    every = np.concatenate(visited)
    assert np.all((every >= lower) & (every <= upper))  # resampled, never outside, never clipped away
    np.testing.assert_allclose(result.best_states, np.tile([1.0, -1.0], (n_chains, 1)), atol=OPTIMUM_TOLERANCE)


def test_circular_variables_wrap_and_illegal_moves_are_redrawn():
    rng = np.random.default_rng(2)
    n_chains = 16
    # Minimum of 1 - cos(x - 3) on [-pi, pi): starting at -3 the short way crosses the wrap at pi.
    def energy(states, chains):
        return BOWL_SCALE * (1.0 - np.cos(states[:, 0] - 3.0))

    forbidden = (-1.0, 1.0)  # the long way round is illegal

    def legal(states, chains):
        return ~((states[:, 0] > forbidden[0]) & (states[:, 0] < forbidden[1]))

    result = anneal(energy, np.full((n_chains, 1), -3.0), lower=np.array([-math.pi]), upper=np.array([math.pi]),
                    max_jump=np.array([0.5]), rng=rng, circular=np.array([True]), legal_fn=legal,
                    config=AnnealingConfig(steps=300))
    assert np.all(np.abs(result.best_states[:, 0] - 3.0) < OPTIMUM_TOLERANCE)
    assert np.all(legal(result.final_states, None))
    assert np.all((result.final_states >= -math.pi) & (result.final_states < math.pi))


def test_same_rng_seed_gives_the_same_chains():
    def run(seed):
        rng = np.random.default_rng(seed)
        centre = np.zeros((8, 3))
        return anneal(_bowl(centre), np.full((8, 3), 0.9), lower=-np.ones(3), upper=np.ones(3),
                      max_jump=np.ones(3), rng=rng, config=AnnealingConfig(steps=100))

    a, b, c = run(5), run(5), run(6)
    np.testing.assert_array_equal(a.best_states, b.best_states)
    assert not np.array_equal(a.best_states, c.best_states)


# ---------------------------------------------------------------------------------- anneal_stream

#: Streamed chains on the bowl: the same tolerance as lock-step annealing (same moves, same schedule).
STREAM_SLOTS = 8
STREAM_CHAINS = 30


def _stream_bowl(prune, seed=0):
    """Stream STREAM_CHAINS bowl chains (target t_j = j / 100 per variable) through STREAM_SLOTS slots;
    return what the callbacks saw."""
    from velvet.grasping.annealing import anneal_stream

    targets = np.zeros((STREAM_SLOTS, 2))
    issued, finished, batch_sizes = [], [], []
    state = {"next": 0}

    def refill(free):
        n = min(len(free), STREAM_CHAINS - state["next"])
        ids = np.arange(state["next"], state["next"] + n)
        state["next"] += n
        targets[free[:n]] = (ids / 100.0)[:, None]
        for slot, j in zip(free[:n], ids):
            issued.append((int(slot), int(j)))
        x0 = np.full((n, 2), 0.9)
        return x0, np.full((n, 2), -1.0), np.full((n, 2), 1.0)

    def energy(x, slots):
        batch_sizes.append(len(x))
        return BOWL_SCALE * ((x - targets[slots]) ** 2).sum(axis=1)

    def finish(slots, best_x, best_e, traces, pruned):
        for s, x, e, tr, p in zip(slots, best_x, best_e, traces, pruned):
            finished.append(dict(slot=int(s), target=float(targets[s, 0]), x=x, e=float(e), trace=tr, pruned=bool(p)))
        return False

    stats = anneal_stream(energy, refill, finish, slots=STREAM_SLOTS, n_vars=2, max_jump=np.array([0.5, 0.5]),
                          rng=np.random.default_rng(seed), config=AnnealingConfig(steps=300), prune=prune)
    return stats, issued, finished, batch_sizes


def test_anneal_stream_runs_every_chain_once_and_reaches_each_optimum():
    stats, issued, finished, batch_sizes = _stream_bowl(prune=())
    assert stats.chains == STREAM_CHAINS == len(finished) and stats.pruned == 0
    assert stats.steps == STREAM_CHAINS * 300
    for f in finished:
        assert np.abs(f["x"] - f["target"]).max() < OPTIMUM_TOLERANCE
        assert not f["pruned"] and np.isfinite(f["trace"]).all()
    # Slots stay full while chains remain: every step's batch has STREAM_SLOTS chains until the
    # source runs dry (the last chains then finish together).
    full_steps = (STREAM_CHAINS // STREAM_SLOTS) * 300
    assert min(batch_sizes[: full_steps // 2]) == STREAM_SLOTS


def test_anneal_stream_prunes_only_chains_above_the_threshold_at_the_checkpoint():
    # Start energy 2 * 1e4 * (0.9 - t)^2 >= 2 * 1e4 * 0.61^2 = 7442: after 1 step no chain is at 0;
    # a threshold no chain can meet after 30 % of the budget prunes them all there, one above every
    # energy prunes none.
    stats, _, finished, _ = _stream_bowl(prune=((0.3, -1.0),))
    assert stats.pruned == STREAM_CHAINS and all(f["pruned"] for f in finished)
    assert stats.steps == STREAM_CHAINS * 90
    assert all(np.isnan(f["trace"][91:]).all() and np.isfinite(f["trace"][:91]).all() for f in finished)
    stats, _, finished, _ = _stream_bowl(prune=((0.3, 1e9),))
    assert stats.pruned == 0 and stats.steps == STREAM_CHAINS * 300
    # A real threshold: exactly the chains whose best energy after 90 steps is above it stop.
    stats, _, finished, _ = _stream_bowl(prune=((0.3, 1.0),))
    for f in finished:
        best_at_checkpoint = np.nanmin(f["trace"][:91])
        assert f["pruned"] == (best_at_checkpoint > 1.0)
