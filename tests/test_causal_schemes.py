"""Causal schemes under imperfect CSI (baselines/causal.py) and the exact grid coupling
(baselines/coupling.py)."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest

import sc3env
from baselines import causal
from baselines.causal import CertaintyEquivalent, ConditionalLaw, Predictive, Stochastic
from baselines.coupling import dp_couple
from baselines.schemes import SCHEMES, JointOptimal
from sc3env import ENV_ID
from sc3env.cycle import optimal_times
from sc3env.env import LoopConstants, StationaryCost
from sc3env.link import rate_bps

CAUSAL = (CertaintyEquivalent, Predictive, Stochastic)


# -- the coupling ----------------------------------------------------------------------------
def _random_curves(rng: np.random.Generator, k: int, g: int) -> np.ndarray:
    c = np.sort(rng.uniform(0.0, 10.0, (k, g + 1)), axis=1)[:, ::-1].copy()
    c[rng.uniform(size=c.shape) < 0.3] = 10.0  # steps: loops unserved below a requirement
    return np.minimum.accumulate(c, axis=1)


def test_dp_couple_is_the_exact_grid_optimum() -> None:
    rng = np.random.default_rng(0)
    for _ in range(150):
        k, g = int(rng.integers(1, 4)), int(rng.integers(1, 7))
        c = _random_curves(rng, k, g)
        res = dp_couple(c)
        best = min(
            sum(c[i, idx[i]] for i in range(k))
            for idx in itertools.product(range(g + 1), repeat=k)
            if sum(idx) <= g
        )
        assert res.index.sum() <= g
        assert math.isclose(res.value, best, rel_tol=0, abs_tol=1e-12)
        assert math.isclose(sum(c[i, res.index[i]] for i in range(k)), best, abs_tol=1e-12)
        assert res.lower_bound <= res.value + 1e-12
    # Batched cells give each cell's own answer.
    cs = np.stack([_random_curves(rng, 3, 5) for _ in range(4)])
    batch = dp_couple(cs)
    for i in range(4):
        one = dp_couple(cs[i])
        assert batch.value[i] == one.value and batch.lower_bound[i] == one.lower_bound


def test_dp_lower_bound_brackets_the_continuous_optimum() -> None:
    """Capped curves ``min(w / (b - r)_+, P)``: the coarse grid's bound is below the fine
    grid's value (an upper bound on the continuous optimum) and the two converge."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        k = 4
        w, r, p = rng.uniform(0.5, 2, k), rng.uniform(0.05, 0.4, k), rng.uniform(5, 20, k)

        def curves(g: int, w: np.ndarray = w, r: np.ndarray = r, p: np.ndarray = p):
            b = np.arange(g + 1) / g  # B = 1
            with np.errstate(divide="ignore"):
                c = np.where(b[None] > r[:, None], w[:, None] / (b[None] - r[:, None]), np.inf)
            return np.minimum(c, p[:, None])

        coarse, fine = dp_couple(curves(20)), dp_couple(curves(640))
        assert coarse.lower_bound <= fine.value + 1e-12
        assert fine.lower_bound <= fine.value
        assert fine.value - fine.lower_bound <= coarse.value - coarse.lower_bound + 1e-12


def test_dp_couple_rejects_bad_curves() -> None:
    with pytest.raises(ValueError, match="non-increasing"):
        dp_couple(np.array([[1.0, 2.0, 0.5]]))
    with pytest.raises(ValueError, match="finite"):
        dp_couple(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="shape"):
        dp_couple(np.array([1.0, 0.5]))


# -- the schemes are causal ------------------------------------------------------------------
def _scramble(env: gym.Env, rng: np.random.Generator) -> dict:
    """Replace every realized channel quantity of the env by noise; returns what to restore."""
    core = env.unwrapped._core
    saved = {"_gains": core._gains, "_snr": core._snr, "_ch_state": core._ch_state}
    core._gains = core._gains * rng.uniform(0.01, 100.0, core._gains.shape)
    core._snr = core._snr * rng.uniform(0.01, 100.0, core._snr.shape)
    st = core._ch_state
    core._ch_state = type(st)(
        st.fading * 7.0, st.los_phase, st.shadowing_db + 9.0, st.position_m * 2.0,
        st.heading_rad, st.waypoint_m, st.cycle,
    )  # fmt: skip
    return saved


def _restore(env: gym.Env, saved: dict) -> None:
    for key, val in saved.items():
        setattr(env.unwrapped._core, key, val)


@pytest.mark.parametrize("cls", CAUSAL)
@pytest.mark.parametrize("statistics", ["estimated", "known"])
def test_causal_schemes_never_read_the_realized_channel(cls: type, statistics: str) -> None:
    kw = {"csi_delay": 1, "csi_estimation_nmse": 0.05, "horizon": 30}
    env_a, env_b = gym.make(ENV_ID, **kw), gym.make(ENV_ID, **kw)
    pol_a = cls(env_a, statistics=statistics)
    pol_b = cls(env_b, statistics=statistics)
    oracle = JointOptimal(env_b)
    obs_a, _ = env_a.reset(seed=9)
    obs_b, _ = env_b.reset(seed=9)
    rng = np.random.default_rng(0)
    oracle_moved = False
    for t in range(6):
        start = np.array([t == 0])
        act_a, _ = pol_a.predict(obs_a, episode_start=start)
        ref_oracle, _ = oracle.predict(obs_b)
        saved = _scramble(env_b, rng)
        act_b, _ = pol_b.predict(obs_b, episode_start=start)
        oracle_moved |= not np.allclose(oracle.predict(obs_b)[0], ref_oracle, atol=1e-4)
        _restore(env_b, saved)
        np.testing.assert_array_equal(act_a, act_b)
        obs_a = env_a.step(act_a)[0]
        obs_b = env_b.step(act_b)[0]
    assert oracle_moved  # the scramble does reach what an oracle reads
    assert cls.privileged is False and SCHEMES[cls.name] is cls


# -- the predictive law ----------------------------------------------------------------------
def test_predictive_is_the_rayleigh_conditional_mean_with_known_statistics() -> None:
    d = 3
    env = gym.make(ENV_ID, csi_delay=d)
    pol = Predictive(env, statistics="known")
    obs, _ = env.reset(seed=4)
    for t in range(8):
        obs2 = np.atleast_2d(obs)
        age = pol._update(obs2, np.array([t == 0]))
        assert age[0] == min(d, t + 1)
        got = pol.predicted_gains(obs2, age)[0]
        stats = env.unwrapped.csi_statistics()
        lg, a = stats["large_scale_gain"], np.tile(stats["fading_coefficient"], 2)
        x = obs[:8].astype(np.float64) * 50.0 + env.unwrapped.gain_center_db
        y = 10.0 ** (x / 10.0)
        a2d = a ** (2 * age[0])
        np.testing.assert_allclose(got, lg * (a2d * y / lg + 1.0 - a2d), rtol=1e-12)
        obs = env.step(pol.predict(obs)[0])[0]


def test_conditional_law_matches_the_gauss_markov_process() -> None:
    """Simulated pairs ``(|h_{t-d}|^2, |h_t|^2)`` of the AR(1): the law's CDF at the
    observed ``y`` fits the empirical conditional distribution."""
    a, d = 0.9, 2
    rng = np.random.default_rng(3)
    n = 400_000
    h0 = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * math.sqrt(0.5)
    h = h0.copy()
    for _ in range(d):
        w = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * math.sqrt(0.5)
        h = a * h + math.sqrt(1 - a * a) * w
    y, p = np.abs(h0) ** 2, np.abs(h) ** 2
    sel = np.abs(y - 1.5) < 0.02
    a2d = a ** (2 * d)
    law = ConditionalLaw(np.ones(1), np.full(1, a2d * 1.5), np.full(1, 1 - a2d))
    for q in (0.3, 1.0, 2.0, 4.0):
        emp = np.mean(p[sel] <= q)
        assert abs(law.cdf(np.full(1, q))[0] - emp) < 0.02
    assert abs(law.mean[0] - p[sel].mean()) < 4.0 * p[sel].std() / math.sqrt(sel.sum())


# -- the Bayes allocation --------------------------------------------------------------------
def _mc_expected_cost(env: gym.Env, law: ConditionalLaw, alloc: dict, n: int, seed: int):
    """Per-sample summed capped cost of an allocation under the law, with the env's own
    cost model (paired samples: the same draws for every allocation)."""
    u = env.unwrapped
    k = u.n_loops
    g = law.sample(np.random.default_rng(seed), n)[:, 0]  # (n, 2K)
    consts = LoopConstants.from_scenario(u.scenario)
    snr = consts.snr_per_gain_hz
    b_u, b_d = alloc["bandwidth_ul_hz"][0], alloc["bandwidth_dl_hz"][0]
    _, _, _, d = optimal_times(
        rate_bps(b_u, snr[:k] * g[:, :k]),
        rate_bps(b_d, snr[k:] * g[:, k:]),
        consts.cpu_hz,
        consts.rho,
        consts.alpha_cycles_per_bit,
        consts.cycle_s,
    )
    return StationaryCost(consts, (n,)).step(d).sum(axis=1)


def test_stochastic_is_never_worse_than_ce_and_predictive_in_expected_cost() -> None:
    wins = 0
    for seed, steps, kw in [
        (0, 10, {"csi_delay": 2}),
        (1, 40, {"csi_delay": 1}),
        (2, 5, {"csi_delay": 4, "speed_m_per_s": 3.0}),
        (3, 20, {"csi_delay": 1, "csi_estimation_nmse": 0.1}),
        (6, 30, {"csi_delay": 3, "n_loops": 6}),
    ]:
        env = gym.make(ENV_ID, **kw)
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            obs = env.step(np.zeros(env.action_space.shape, dtype=np.float32))[0]
        allocs = {}
        for cls in CAUSAL:
            pol = cls(env, statistics="known")
            pol.predict(obs)
            allocs[cls.name] = pol.last_allocation
        stoch = Stochastic(env, statistics="known")
        obs2 = np.atleast_2d(obs)
        law = stoch.laws(obs2, stoch._update(obs2, None))
        c = {name: _mc_expected_cost(env, law, a, 200_000, seed) for name, a in allocs.items()}
        for other in ("CertaintyEquivalent", "Predictive"):
            diff = c["Stochastic"] - c[other]
            se = diff.std() / math.sqrt(diff.size)
            assert diff.mean() <= 3.0 * se + 1e-3 * c[other].mean(), (kw, other)
            wins += diff.mean() < -3.0 * se
    assert wins >= 3  # and it is strictly better somewhere


def test_stochastic_convergence_grid_and_quadrature_doubled() -> None:
    """The allocation's expected cost (one common high-accuracy evaluation) moves by less
    than 0.1% when the grid, the quadrature and the table are doubled."""
    for seed, steps in [(0, 10), (2, 100)]:
        env = gym.make(ENV_ID, csi_delay=2)
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            obs = env.step(np.zeros(env.action_space.shape, dtype=np.float32))[0]
        base = Stochastic(env, statistics="known")
        fine = Stochastic(
            env, statistics="known", grid=64, nodes=24, table=800, polish=16, split_iterations=8
        )
        base.predict(obs)
        fine.predict(obs)
        obs2 = np.atleast_2d(obs)
        law = base.laws(obs2, base._update(obs2, None))
        a = _mc_expected_cost(env, law, base.last_allocation, 400_000, 1)
        b = _mc_expected_cost(env, law, fine.last_allocation, 400_000, 1)
        diff = a - b
        rel = diff.mean() / b.mean()
        assert abs(rel) < 1e-3 + 3 * diff.std() / math.sqrt(diff.size) / b.mean()
        lb, value = base.last_bounds
        assert lb[0] <= value[0]


# -- modes, batches, sizes -------------------------------------------------------------------
@pytest.mark.parametrize("cls", CAUSAL)
def test_vector_env_and_single_envs_agree(cls: type) -> None:
    kw = {"csi_delay": 1, "horizon": 20}
    seeds = [5, 6, 7]
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", **kw)
    vpol = cls(venv.unwrapped, statistics="estimated")
    vobs, _ = venv.reset(seed=seeds)
    singles = [gym.make(ENV_ID, **kw) for _ in seeds]
    spols = [cls(e, statistics="estimated") for e in singles]
    sobs = [e.reset(seed=s)[0] for e, s in zip(singles, seeds, strict=True)]
    for t in range(4):
        start = np.full(3, t == 0)
        vact, _ = vpol.predict(vobs, episode_start=start)
        assert vact.shape == (3, 8)
        for i in range(3):
            sact, _ = spols[i].predict(sobs[i], episode_start=start[:1])
            np.testing.assert_allclose(vact[i], sact, atol=2e-3)
            sobs[i] = singles[i].step(vact[i])[0]
        vobs = venv.step(vact)[0]
        for i in range(3):
            np.testing.assert_array_equal(vobs[i], sobs[i])


@pytest.mark.parametrize("cls", CAUSAL)
def test_dynamic_mode_runs_and_is_finite(cls: type) -> None:
    env = gym.make(ENV_ID, cost_mode="dynamic", csi_delay=1, csi_noise_std_db=2.0, horizon=15)
    pol = cls(env)
    obs, _ = env.reset(seed=2)
    total = 0.0
    for t in range(15):
        act, _ = pol.predict(obs, episode_start=np.array([t == 0]))
        assert env.action_space.contains(act)
        obs, reward, _, trunc, _ = env.step(act)
        assert np.isfinite(reward)
        total += reward
    assert trunc and total < 0


def test_stochastic_runs_at_k64_and_uses_the_whole_cell() -> None:
    env = gym.make(ENV_ID, n_loops=64, csi_delay=1)
    pol = Stochastic(env)
    obs, _ = env.reset(seed=0)
    act, _ = pol.predict(obs)
    alloc = pol.last_allocation
    total = alloc["bandwidth_ul_hz"].sum() + alloc["bandwidth_dl_hz"].sum()
    assert total <= env.unwrapped.scenario.bandwidth_hz * (1 + 1e-6)  # + unserved slivers
    assert np.isfinite(pol.last_bounds[1]).all()
    info = env.step(act)[4]
    assert np.isfinite(info["excess_cost"]).all()


def test_bad_arguments_raise() -> None:
    env = gym.make(ENV_ID, csi_delay=1)
    with pytest.raises(ValueError, match="statistics must be one of"):
        Predictive(env, statistics="oracle")
    with pytest.raises(ValueError, match="grid must be an integer"):
        Stochastic(env, grid=1)
    with pytest.raises(ValueError, match="per-loop CPUs"):
        Stochastic(gym.make(ENV_ID, cpu_mode="shared"))
    with pytest.raises(ValueError, match="duplex='fdd'"):
        Stochastic(gym.make(ENV_ID, duplex="tdd"))
    pol = CertaintyEquivalent(env)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="observation must have"):
        pol.predict(np.zeros(5, dtype=np.float32))
    assert isinstance(sc3env.MultiLoopEnv, type) and causal.STATISTICS == ("estimated", "known")


def test_csi_study_writes_its_table_and_figure(tmp_path) -> None:
    from evaluation.csi_study import run

    res = run(
        tmp_path,
        seeds=(3, 4),
        delays=(0, 2),
        speeds=(1.5, 15.0),
        schemes=("JointOptimal", "CertaintyEquivalent"),
        env_overrides={"horizon": 6},
    )
    assert (tmp_path / "csi_study.csv").exists() and (tmp_path / "csi_study.png").exists()
    assert len(res["rows"]) == 2 * 2 * 2 * 2
    by = {(r["scheme"], r["speed_m_per_s"], r["csi_delay"]): r for r in res["summary"]}
    # With fresh CSI certainty equivalence is the oracle: the same allocation, cost and gap 0.
    for speed in (1.5, 15.0):
        ce, oracle = by[("CertaintyEquivalent", speed, 0)], by[("JointOptimal", speed, 0)]
        assert math.isclose(ce["mean"], oracle["mean"], rel_tol=1e-4)
        assert by[("JointOptimal", speed, 2)]["gap_pct"] == 0.0
    with pytest.raises(ValueError, match="unknown scheme"):
        run(tmp_path, schemes=("Nope",))
