"""Tests of the simulated quantized control loops (sc3env.plant_sim) and `evaluate.py bound`.

What is checked: the bits sent never exceed the cycle's budget; loops are stable above the
intrinsic rate by a margin and their state grows below it; the long-run cost is never below
the paper's lower bound beyond Monte-Carlo error (4 standard errors from independent
replicas); runs are reproducible from a seed; at a very high rate the cost tends to the
full-information floor ``tr(Sigma_v S)``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sc3env.config import LoopConfig
from sc3env.control import Plant, lqr_cost_bound, riccati_pair
from sc3env.plant_sim import (
    SimulatedCost,
    diagonal_plant,
    isotropic_plant,
    plant_from_loop,
    random_plant,
    resolve_code,
    scalar_plant,
)
from sc3env.plant_sim.codes import encode_entropy, encode_fixed

ENTROPY_AND_FIXED = ("ecsq", "ecdq", "fixed")


def _plants() -> dict[str, Plant]:
    return {
        "paper": Plant.paper(),
        "scalar": scalar_plant(2.0, 1.0),
        "random10": random_plant(10, 5.0, 3),
    }


def _long_run(
    sim: SimulatedCost, task_bits: np.ndarray | float, cycles: int, warmup: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-replica time averages of the raw cost and of the error part of the cost."""
    cost = np.zeros(sim.shape)
    err = np.zeros(sim.shape)
    for i in range(warmup + cycles):
        c = sim.step(task_bits)
        if i >= warmup:
            cost += c
            err += sim.error_cost
    return cost / cycles, err / cycles


def _growth_per_cycle(sim: SimulatedCost, task_bits: np.ndarray, cycles: int) -> np.ndarray:
    """Mean over replicas of ``log2 |x|^2`` growth per cycle, from a far-out initial state."""
    sim.reset(7, initial_scale=1e12)
    start = np.log2(sim.state_norm2())
    for _ in range(cycles):
        sim.step(task_bits)
    return ((np.log2(sim.state_norm2()) - start) / cycles).mean(axis=-1)


# ---------------------------------------------------------------------------------------------
# Plants
# ---------------------------------------------------------------------------------------------
def test_random_plant_has_the_requested_intrinsic_rate() -> None:
    p = random_plant(12, 7.5, 11, coupling=0.8)
    assert p.log2_det_a == pytest.approx(7.5, rel=1e-10)
    eig = np.abs(np.linalg.eigvals(p.a))
    assert np.all(eig > 1.0)  # every mode unstable: data-rate threshold = log2|det A|
    assert np.sum(np.log2(eig)) == pytest.approx(7.5, rel=1e-9)
    assert not np.allclose(p.a, np.diag(np.diag(p.a)))  # a real, non-diagonal matrix
    np.testing.assert_array_equal(random_plant(12, 7.5, 11, coupling=0.8).a, p.a)


def test_helpers_and_loopconfig_plant() -> None:
    assert isotropic_plant(100, 50.0, 0.01).log2_det_a == pytest.approx(50.0)
    np.testing.assert_allclose(isotropic_plant(100, 50.0, 0.01).a, Plant.paper().a)
    d = diagonal_plant([2.0, 0.5, 4.0])
    assert d.log2_det_a == pytest.approx(2.0)
    p = plant_from_loop(LoopConfig.paper())
    np.testing.assert_allclose(p.a, np.sqrt(2.0) * np.eye(100))
    np.testing.assert_allclose(p.sigma_v, 0.01 * np.eye(100))
    assert (p.lqr_scale, p.lqr_floor) == pytest.approx((1.0, 1.0))
    with pytest.raises(ValueError, match=r"loop\.plant"):
        plant_from_loop(LoopConfig.paper(lqr_scale=2.0))
    with pytest.raises(ValueError, match="log2_det_a"):
        random_plant(4, -1.0, 0)
    with pytest.raises(ValueError, match="a_diag"):
        diagonal_plant([1.0, 0.0])


def test_validation_names_the_field() -> None:
    p = scalar_plant()
    with pytest.raises(ValueError, match="code"):
        SimulatedCost(p, 0, code="lattice")
    with pytest.raises(ValueError, match="batch_shape"):
        SimulatedCost(p, 0, batch_shape=(0,))
    with pytest.raises(ValueError, match="margin_sd"):
        SimulatedCost(p, 0, margin_sd=-1.0)
    with pytest.raises(ValueError, match="min_rate"):
        SimulatedCost(p, 0, min_rate="fast")
    sim = SimulatedCost([p, p], 0, batch_shape=(3,))
    with pytest.raises(ValueError, match="task_bits"):
        sim.step(np.ones(4))
    with pytest.raises(ValueError, match="task_bits"):
        sim.step(-1.0)
    with pytest.raises(ValueError, match="task_bits"):
        sim.step(np.nan)
    with pytest.raises(ValueError, match="initial_scale"):
        sim.reset(0, initial_scale=0.0)
    assert resolve_code("auto", 100) == "ecsq" and resolve_code("auto", 10) == "fixed"


def test_shapes_and_mixed_dimensions() -> None:
    plants = [Plant.paper(), scalar_plant(), random_plant(5, 2.0, 0), scalar_plant(1.5)]
    sim = SimulatedCost(plants, 0, batch_shape=(2, 3))
    assert sim.shape == (2, 3, 4)
    bits = np.broadcast_to(np.array([200.0, 6.0, 12.0, 5.0]), sim.shape)
    c = sim.step(bits)
    assert c.shape == sim.shape == sim.excess.shape == sim.bits_used.shape
    np.testing.assert_allclose(sim.excess, c - sim.floor)
    expected = [
        lqr_cost_bound(d, q.n_state, q.log2_det_a, q.lqr_scale, q.lqr_floor)
        for d, q in zip(bits[0, 0], plants, strict=True)
    ]
    np.testing.assert_allclose(sim.bound(bits)[0, 0], expected)
    assert expected[0] == pytest.approx(1.0 + 1.0 / (2**3 - 1))
    single = SimulatedCost(Plant.paper(), 0, batch_shape=5)
    assert single.step(300.0).shape == (5,)


# ---------------------------------------------------------------------------------------------
# The bit budget
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("code", ENTROPY_AND_FIXED)
@pytest.mark.parametrize("name", ["paper", "scalar", "random10"])
def test_bits_never_exceed_the_budget(code: str, name: str) -> None:
    p = _plants()[name]
    rng = np.random.default_rng(5)
    sim = SimulatedCost(p, 1, batch_shape=(24,), code=code)
    n, a = p.n_state, p.log2_det_a
    for i in range(40):
        # Budgets from nothing to plenty, fractional, and an outage every 7 cycles.
        d = rng.uniform(0.0, a + 3.0 * n + 4.0, size=24)
        d[:3] = (0.0, 0.4, 1.7)
        if i % 7 == 6:
            d[:] = 0.0
        sim.step(d)
        assert np.all(sim.bits_used <= d + 1e-12)
        assert np.all(sim.bits_used >= 0.0)
        if code == "fixed":
            assert np.all(sim.bits_used == np.floor(sim.bits_used))


def test_encoders_on_gaussian_data_match_their_model() -> None:
    rng = np.random.default_rng(0)
    lam = np.full((4000, 20), 3.0)
    y = rng.standard_normal(lam.shape) * np.sqrt(lam)
    budget = np.full(4000, 50.0)
    for dither in (False, True):
        yq, post, bits = encode_entropy(
            y,
            lam,
            budget,
            rng.random(lam.shape),
            dither=dither,
            margin_sd=1.0,
            escape_prob=2.0**-3,
            min_rate=np.zeros(4000),
        )
        assert np.all(bits <= budget)
        assert np.mean(bits) > 0.97 * 50.0  # the refinement layer spends the slack
        mse, model = np.mean((y - yq) ** 2), np.mean(post)
        # The decoder's model is the Gaussian one; the few rows that overflow were chosen for
        # their atypical data, which biases their errors upward a little (about 5% here).
        assert mse == pytest.approx(model, rel=0.1)
        # 2.5 bits per component, 20 components: within 4 dB of D(R) = 2^(-2R) lam (the
        # scalar quantizer's 1.53 dB plus the hard-budget overheads, about 2.5 + sd(L) bits).
        assert 10 * math.log10(mse / (lam[0, 0] * 2.0 ** (-5.0))) < 4.0
    yq, post, bits = encode_fixed(y, lam, budget)
    assert np.all(bits == 50.0)
    assert np.mean((y - yq) ** 2) < np.mean(post)  # zooming over-states overload cells


# ---------------------------------------------------------------------------------------------
# Stability
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "code", "above_per_dim"),
    [
        ("paper", "ecsq", 0.3),
        ("paper", "fixed", 0.5),
        ("scalar", "fixed", 2.0),
        ("random10", "fixed", 0.8),
        ("random10", "ecsq", 0.8),
    ],
)
def test_stable_above_the_intrinsic_rate_unstable_below(
    name: str, code: str, above_per_dim: float
) -> None:
    p = _plants()[name]
    n, a = p.n_state, p.log2_det_a
    d = np.array([[0.0], [0.8 * a], [a + above_per_dim * n], [a + 2.0 * above_per_dim * n]])
    sim = SimulatedCost(p, 0, batch_shape=(4, 4), code=code)
    growth = _growth_per_cycle(sim, d, 30)
    assert growth[0] > 0.5 * 2.0 * a / n  # no bits: grows like |det A|^(2/n) per dimension
    assert growth[1] > 0.0  # below the intrinsic rate the state grows (data-rate theorem)
    assert growth[2] < 0.0 and growth[3] < 0.0  # above it by a margin the state contracts
    # ... and from the stationary start the long-run cost stays finite.
    sim.reset(1)
    _long_run(sim, d, 200, 0)
    assert not np.any(sim.diverged[2:])
    assert np.all(np.isfinite(sim.cost[2:]))


def test_unstable_loops_are_frozen_with_infinite_cost_and_no_warnings() -> None:
    sim = SimulatedCost(scalar_plant(4.0, 1.0), 0, batch_shape=(3,), code="fixed")
    with np.errstate(all="raise"):
        for _ in range(120):
            c = sim.step(np.array([0.0, 1.0, 8.0]))
    assert sim.diverged.tolist() == [True, True, False]
    assert np.isinf(c[:2]).all() and np.isfinite(c[2])


# ---------------------------------------------------------------------------------------------
# The bound
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "code", "per_dim"),
    [
        ("paper", "ecsq", (0.5, 1.0, 2.5)),
        ("paper", "fixed", (1.5, 3.0)),
        ("scalar", "fixed", (2.0, 4.0, 7.0)),
        ("random10", "auto", (1.0, 2.0, 4.0)),
    ],
)
def test_long_run_cost_is_not_below_the_bound(
    name: str, code: str, per_dim: tuple[float, ...]
) -> None:
    p = _plants()[name]
    d = p.log2_det_a + p.n_state * np.asarray(per_dim)[:, None]
    replicas = 12
    sim = SimulatedCost(p, 3, batch_shape=(d.shape[0], replicas), code=code)
    cost, err = _long_run(sim, d, 160, 60)
    bound = sim.bound(d)[:, 0]
    for est in (cost, p.lqr_floor + err):  # the raw cost and its low-variance twin
        mean = est.mean(axis=1)
        se = est.std(axis=1, ddof=1) / math.sqrt(replicas)
        assert np.all(mean >= bound - 4.0 * se), (name, code, mean, se, bound)
    # The separation identity: both estimate the same long-run cost.
    diff = cost - (p.lqr_floor + err)
    se_diff = diff.std(axis=1, ddof=1) / math.sqrt(replicas)
    assert np.all(np.abs(diff.mean(axis=1)) <= 4.0 * se_diff + 1e-12)


def test_r_positive_plant_respects_the_bound() -> None:
    p = scalar_plant(2.0, 1.0, r=1.0)
    s, _ = riccati_pair(p.a, p.b, p.q, p.r)
    assert p.lqr_floor == pytest.approx(float(s[0, 0]))
    d = np.array([[3.0], [6.0]])
    sim = SimulatedCost(p, 2, batch_shape=(2, 12), code="fixed")
    _, err = _long_run(sim, d, 250, 50)
    mean = p.lqr_floor + err.mean(axis=1)
    se = err.std(axis=1, ddof=1) / math.sqrt(12)
    assert np.all(mean >= sim.bound(d)[:, 0] - 4 * se)


@pytest.mark.parametrize("code", ENTROPY_AND_FIXED)
def test_full_information_limit_approaches_the_floor(code: str) -> None:
    p = Plant.paper()
    sim = SimulatedCost(p, 4, batch_shape=(8,), code=code)
    cost, err = _long_run(sim, 100.0 * 30.0, 150, 10)  # 30 bits per dimension
    assert err.mean() < 1e-12 * p.lqr_floor * 1e3  # the decoder's error is ~2^-60 small
    se = cost.std(ddof=1) / math.sqrt(cost.size)
    assert abs(cost.mean() - p.lqr_floor) < 4.0 * se + 1e-9


# ---------------------------------------------------------------------------------------------
# Determinism
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("code", ENTROPY_AND_FIXED)
def test_same_seed_same_run(code: str) -> None:
    plants = [Plant.paper(), random_plant(6, 3.0, 2)]

    def run(sim: SimulatedCost) -> np.ndarray:
        rng = np.random.default_rng(9)
        out = []
        for _ in range(15):
            out.append(sim.step(rng.uniform(40.0, 200.0, size=sim.shape)))
        return np.array(out)

    a = run(SimulatedCost(plants, 42, batch_shape=(3,), code=code))
    sim = SimulatedCost(plants, 42, batch_shape=(3,), code=code)
    b = run(sim)
    np.testing.assert_array_equal(a, b)
    sim.reset(42)
    np.testing.assert_array_equal(run(sim), a)
    c = run(SimulatedCost(plants, 43, batch_shape=(3,), code=code))
    assert not np.array_equal(a, c)


def test_one_generator_per_replica_reproduces_single_runs() -> None:
    plants = [Plant.paper(), random_plant(4, 2.0, 1)]
    for code in ("ecdq", "fixed"):
        batch = SimulatedCost(plants, batch_shape=(2,), code=code)
        batch.reset([np.random.default_rng(11), np.random.default_rng(12)])
        singles = [SimulatedCost(plants, code=code) for _ in range(2)]
        for s, seed in zip(singles, (11, 12), strict=True):
            s.reset([np.random.default_rng(seed)])
        bits = np.array([[150.0, 9.0], [80.0, 4.0]])
        for _ in range(5):
            c = batch.step(bits)
            for r, s in enumerate(singles):
                np.testing.assert_allclose(s.step(bits[r]), c[r], rtol=1e-12)
    with pytest.raises(ValueError, match="rng"):
        batch.reset([np.random.default_rng(0)])


def test_env_cost_mode_seam() -> None:
    """``cost_mode="simulated"`` through the env's CostModel seam: finite excess >= 0, and a
    vector env reproduces the single envs (each env draws from its own generator)."""
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("sc3env.env")
    from sc3env.scenario import register_cost_mode

    register_cost_mode("simulated", "sc3env.plant_sim.cost:SimulatedCostModel")
    venv = gym.make_vec(
        "sc3env/MultiLoop-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        n_loops=3,
        cost_mode="simulated",
    )
    venv.reset(seed=[3, 4])
    actions = [venv.action_space.sample() for _ in range(6)]
    rewards = []
    for a in actions:
        _, r, _, _, info = venv.step(a)
        rewards.append(r)
        assert np.all(np.isfinite(info["excess_cost"])) and np.all(info["excess_cost"] >= 0)
        assert np.all(info["sim_bits_used"] <= info["task_bits"] + 1e-9)
    for i, seed in enumerate((3, 4)):
        env = gym.make("sc3env/MultiLoop-v0", n_loops=3, cost_mode="simulated")
        env.reset(seed=seed)
        for a, r in zip(actions, rewards, strict=True):
            assert env.step(a[i])[1] == pytest.approx(r[i], rel=1e-12, abs=1e-12)


def test_simulated_cost_model_is_an_ordinary_cost_model() -> None:
    """``SimulatedCostModel`` is a module-level :class:`CostModel` subclass that
    ``resolve_cost_model("simulated")`` returns (no lazy class, no patched names), the old
    entry point resolves to the same class, and an env holding it pickles and deep-copies."""
    import copy
    import pickle

    import sc3env.plant_sim as plant_sim
    from sc3env.costs import CostModel, resolve_cost_model
    from sc3env.plant_sim import cost as cost_module
    from sc3env.scenario import COST_MODES

    cls = resolve_cost_model("simulated")
    assert cls is cost_module.SimulatedCostModel is plant_sim.SimulatedCostModel
    assert isinstance(cls, type) and issubclass(cls, CostModel) and cls is not CostModel
    assert (cls.__module__, cls.__qualname__) == ("sc3env.plant_sim.cost", "SimulatedCostModel")
    assert "SimulatedCostModel" in vars(cost_module)
    assert not hasattr(plant_sim, "__getattr__") and not hasattr(cost_module, "__getattr__")
    assert COST_MODES["simulated"] == "sc3env.plant_sim.cost:SimulatedCostModel"
    assert pickle.loads(pickle.dumps(cls)) is cls

    from sc3env.env import MultiLoopEnv

    env = MultiLoopEnv(n_loops=2, cost_mode="simulated")
    env.reset(seed=5)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    env.step(action)
    twins = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    ref = env.step(action)
    for twin in twins:
        out = twin.step(action)
        np.testing.assert_array_equal(out[0], ref[0])
        assert out[1] == ref[1]
        np.testing.assert_array_equal(out[4]["sim_cost"], ref[4]["sim_cost"])


# ---------------------------------------------------------------------------------------------
# evaluate.py bound
# ---------------------------------------------------------------------------------------------
def test_bound_main_quick(tmp_path) -> None:
    from evaluation.bound import main

    assert main(["--out", str(tmp_path), "--quick", "--no-progress", "--seed", "3"]) == 0
    for name in (
        "summary.md",
        "config.json",
        "bound_sweep.csv",
        "bound_cost_vs_rate.png",
        "bound_gap.png",
        "stability.csv",
        "stability_thresholds.csv",
        "stability_growth.png",
        "stability_threshold_vs_intrinsic.png",
        "dynamic_trace.csv",
        "dynamic_vs_simulated.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["args"]["seed"] == 3 and "numpy" in cfg["versions"]
    rows = (tmp_path / "bound_sweep.csv").read_text().splitlines()
    header = rows[0].split(",")
    i_cost, i_bound, i_se = (header.index(k) for k in ("cost_sep", "bound", "excess_se"))
    i_bits, i_used = header.index("task_bits"), header.index("bits_used_max")
    for row in rows[1:]:
        f = row.split(",")
        assert float(f[i_used]) <= float(f[i_bits])
        if f[i_cost] not in ("inf", "nan"):
            assert float(f[i_cost]) >= float(f[i_bound]) - 4 * float(f[i_se]) - 1e-12
